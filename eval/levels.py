"""The levels of the evaluation protocol (`eval.protocol` re-exports this module's names): their
names and the `--levels` spec, each level's TaskSet, the one TaskSet the rollout of every level
runs on, and `ProtocolError`, the error of bad protocol arguments."""
from __future__ import annotations

from eval import variants
from vimajax import rollout as ro
from vimajax.tasks import PARTITIONS

EVAL_LEVELS = ("L1", "L2", "L3", "L4")


class ProtocolError(ValueError):
  """Bad protocol arguments (levels, policy, executor)."""


def parse_levels(spec: str) -> list[str]:
  """"L1..L4" (a range), "L1,L3" (a list) or "L2" -> level names; unknown names are an error."""
  spec = (spec or "").replace(" ", "")

  def check(name):
    if name not in EVAL_LEVELS:
      raise ProtocolError(f"unknown level {name!r}; valid levels: {', '.join(EVAL_LEVELS)} "
                          f"(a range L1..L4 or a list L1,L3)")
    return name

  if ".." in spec:
    a, _, b = spec.partition("..")
    i, j = EVAL_LEVELS.index(check(a)), EVAL_LEVELS.index(check(b))
    if i > j:
      raise ProtocolError(f"empty level range {spec!r}")
    return list(EVAL_LEVELS[i:j + 1])
  names = [check(x) for x in spec.split(",") if x] if spec else []
  if not names:
    raise ProtocolError(f"no levels given; valid levels: {', '.join(EVAL_LEVELS)}")
  return list(dict.fromkeys(names))


def level_taskset(level: str, tasks=None, variant: str | None = None):
  """The TaskSet of a level (its tasks in paper order, optionally a subset) and variant notes."""
  names = list(PARTITIONS[level])
  if tasks:
    bad = sorted(set(tasks) - set(names))
    if bad:
      raise ProtocolError(f"tasks {bad} are not in level {level}; its tasks: {', '.join(names)}")
    names = [n for n in names if n in tasks]
  configs, notes = {}, {}
  if variant == "more_distractors":
    from vimajax.tasks import task_config
    for n in names:
      cfg, field = variants.more_distractors(n, task_config(n, level))
      configs[n], notes[n] = cfg, field or "unsupported"
  return ro.TaskSet(names, level, configs=configs or None), notes


def rollout_taskset(variant: str | None = None):
  """The TaskSet the rollout of every level runs on: all tasks of L1-L4 (paper order), each with
  its config at the first level that has it. The rollout reads a config only through the step
  limit, so one compiled program serves all levels when every task's limit agrees across levels
  (it does for the standard pools); None where a variant makes them differ (then per level)."""
  first, limits = {}, {}
  for level in EVAL_LEVELS:
    ts, _ = level_taskset(level, None, variant)
    for name, cfg, lim in zip(ts.names, ts.cfgs, ts.limits.tolist()):
      if limits.setdefault(name, lim) != lim:
        return None
      first.setdefault(name, cfg)
  names = sorted(first, key=lambda n: ro.TASK_NAMES.index(n))
  return ro.TaskSet(names, None, configs=first)
