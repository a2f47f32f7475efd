"""The four-level evaluation protocol (vima-bench §5, vima-policy §9.5):

  python -m eval.protocol --levels L1..L4 --policy oracle [--episodes-per-task 200]
      [--num-envs N] [--out DIR] [--variant more_distractors|masked_prompt|corrupted_prompt]
      [--executor kinematic|physics] [--paper-size 200M]
  python -m eval.protocol --levels L1,L3 --checkpoint RUN_DIR ...

Per level, every task of the level (PARTITIONS, paper order) runs `episodes_per_task` episodes with
the level's pools, in mixed-task batches of `num_envs` envs through ONE compiled rollout
(`vimajax.rollout_queue`: policy inference, executor and success checks in one `lax.while_loop`, no
host round trip per step; the step limit is oracle_max_steps + 2). The levels share that program:
it runs on `rollout_taskset`, all 17 tasks, since a task's level config reaches the rollout only
through its step limit, the same at every level (the episodes are sampled per level). Results: per-task success, level means with
the paper's truncation, and the paper's numbers beside (`eval.tables`). Agents are scored with
the oracle-only goals of tasks 04/05 skipped (VIMA's default); the oracle runs with them included,
as in data generation, because its first step there moves a conflict distractor whose goal would
otherwise stay pending (vima-bench 7.4).

Seeds (fixed, disjoint from training): episode e of (level, task), sampling attempt a, uses
`fold_in(episode_key(task, level, e, seed=EVAL_SEED), a)`. Training data uses the level "train"
(a different fold-in) and generation seed 0, so no evaluation key equals a training key. As in
VIMA's evaluation wrapper, a failed sampling (Episode.ok False) is retried with the next attempt,
up to MAX_ATTEMPTS; an episode never sampled counts as a failure and is reported ("unsampled").
The rollout's own randomness (oracle pick points, sampling policies) uses attempt ROLLOUT_STREAM.

Levels and their TaskSets live in `eval.levels`, keys and sampling in `eval.sampling`, checkpoint
loading and an agent's inputs in `eval.agents`, the time breakdown in `eval.profile`; this module
re-exports their names.

Time: a worker thread samples the levels in order, each behind the rollouts of the levels before
it; lockstep calls take a level's episodes longest step limit first (a call lasts as long as its
slowest env) and build the next call's prompts while the device runs. Each level's info["time"]
says where its wall time went (sampling, prompts, rollout, ticks, compiles).
"""
from __future__ import annotations

import argparse
import collections
import concurrent.futures
import json
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from eval import profile, tables, variants
from eval.agents import agent_io, load_checkpoint
from eval.executors import EXECUTORS, captures_graphs, make_executor  # noqa: F401
from eval.levels import (  # noqa: F401
    EVAL_LEVELS, ProtocolError, level_taskset, parse_levels, rollout_taskset)
from eval.sampling import (  # noqa: F401
    EVAL_SEED, MAX_ATTEMPTS, ROLLOUT_STREAM, _keys, _level_sampler, _sample_level, _set, eval_key,
    sample_level)
from vimajax import policy as pol
from vimajax import rollout as ro

PROBES = (None, "tick", "physics")


def make_level_runner(ts, policy_factory, executor="kinematic", *, num_envs: int, queue: int = 1,
                      observer=None, include_oracle_goals: bool = False,
                      start_lanes: int | None = None):
  """(policy, run) for `run_level`: `policy_factory(ts)` and its compiled rollout on TaskSet ts
  (`rollout_queue.make_runner`); ts may be `rollout_taskset()`, shared by every level."""
  from vimajax.rollout_queue import make_runner
  policy = policy_factory(ts)
  ex = ro.KinematicExecutor() if executor == "kinematic" else executor
  return policy, make_runner(ts, policy, ex, num_envs=num_envs, queue=queue, observer=observer,
                             include_oracle_goals=include_oracle_goals, start_lanes=start_lanes)


def run_level(level: str, policy_factory, *, episodes_per_task: int = 200, num_envs: int = 64,
              variant: str | None = None, executor="kinematic", observer=None, prompt_builder=None,
              tasks=None, seed: int = EVAL_SEED, log=print,
              include_oracle_goals: bool = False, queue: int = 1,
              start_lanes: int | None = None, runner=None, sampled=None) -> tuple[dict, dict]:
  """One level -> ({task: cell}, info). policy_factory(taskset) -> Policy; prompt_builder(episodes,
  taskset, keys) -> PromptObs [B] for policies that need a prompt. include_oracle_goals: goal
  updates also test the oracle-only goals (tasks 04/05), as in data generation; the oracle needs it
  (spec 7.4: with them skipped, a moved conflict distractor's goal is never removed). queue > 1:
  calls of num_envs x queue episodes through the num_envs slots of `vimajax.rollout_queue` (the
  same episodes as lockstep batches, without waiting for each batch's slowest env); start_lanes:
  at most this many slots start an episode per step (`rollout_queue.queued_rollout`; None: all).
  runner: (policy, run) from `make_level_runner` to reuse across levels (None: built here on the
  level's TaskSet). sampled: the level's `sample_level` output or a Future of it (None: sampled
  here). info["time"]: where the level's wall time went (`eval.profile`).

  Lockstep calls (queue 1) take the episodes longest step limit first, so a call's episodes end
  near the same tick (a call lasts as long as its slowest env); the next call's prompts are built
  on the host while the device runs the current one. Neither changes an episode (its outcome
  depends only on its own request: `rollout_queue`)."""
  t0, window = time.time(), profile.CompileWindow()
  if sampled is None:
    sampled = sample_level(level, tasks, variant, episodes_per_task, num_envs, seed)
  elif hasattr(sampled, "result"):
    sampled = sampled.result()
  ts, notes, jobs, eps, keys, ok, attempt = (sampled[k] for k in (
      "ts", "notes", "jobs", "eps", "keys", "ok", "attempt"))
  t_sample = time.time() - t0
  policy, run = runner or make_level_runner(ts, policy_factory, executor, num_envs=num_envs,
                                             queue=queue, observer=observer,
                                             include_oracle_goals=include_oracle_goals,
                                             start_lanes=start_lanes)
  n, cap = len(jobs), num_envs * queue
  limit = ts.limits[[ts.names.index(j[0]) for j in jobs]]
  order = np.argsort(-limit, kind="stable") if queue == 1 else np.arange(n)
  calls = [_call_rows(order[s:s + cap], cap) for s in range(0, n, cap)]
  succ, steps, trunc = np.zeros(n, bool), np.zeros(n, np.int32), np.zeros(n, bool)
  clock = collections.Counter()

  def inputs(idx, pad):
    t = time.time()
    rows = jax.tree.map(lambda x: x[pad], eps)  # host: the prompts read them there
    prompts = prompt_builder(rows, ts, keys[pad]) if policy.needs_prompt else None
    clock["prompt_s"] += time.time() - t
    return jax.tree.map(jnp.asarray, rows), prompts

  parts0 = collections.Counter(getattr(prompt_builder, "clock", {}))
  ticks, nxt = [], inputs(*calls[0])
  for i, (idx, pad) in enumerate(calls):
    t, c = time.time(), window.seconds()
    pending = run(*nxt, jnp.asarray(keys[pad]), len(idx))  # dispatched; compiles on first call
    clock["compile_s"] += window.seconds() - c
    clock["rollout_s"] += time.time() - t
    if i + 1 < len(calls):  # host work while the device runs this call
      nxt = inputs(*calls[i + 1])
    t = time.time()
    fin, st, tr = jax.device_get((pending.final_success, pending.steps, pending.truncated))
    clock["rollout_s"] += time.time() - t
    m = len(idx)
    succ[idx] = np.asarray(fin)[:m] & ok[idx]
    steps[idx] = np.asarray(st)[:m]
    trunc[idx] = np.asarray(tr)[:m]
    ticks.append(int(steps[idx].max()) if queue == 1 else None)
  cells = {}
  for name in ts.names:
    sel = np.asarray([j[0] == name for j in jobs])
    cells[name] = dict(success=int(succ[sel].sum()), episodes=int(sel.sum()),
                       truncated=int(trunc[sel].sum()), unsampled=int((~ok[sel]).sum()),
                       retried=int((attempt[sel] > 0).sum()),
                       mean_steps=float(steps[sel & ok].mean()) if (sel & ok).any() else None)
    if notes:
      cells[name]["variant"] = notes[name]
  rollout_compiles = window.summary()
  rollout_compiles["in_calls_secs"] = round(clock["compile_s"], 3)
  timing = profile.level_breakdown(
      sample_wait_s=t_sample, sample_work_s=sampled["work_s"],
      sample_compiles=sampled["compiles"], prompt_s=clock["prompt_s"],
      rollout_s=clock["rollout_s"], rollout_compiles=rollout_compiles, ticks=ticks,
      num_envs=num_envs, agent_steps=steps.sum(), episodes=n)
  parts = collections.Counter(getattr(prompt_builder, "clock", {}))
  parts.subtract(parts0)
  timing["prompt_parts"] = {k: round(v, 3) for k, v in parts.items()}
  info = dict(wall_s=time.time() - t0, sample_s=t_sample, max_steps=ts.max_steps,
              num_envs=num_envs, queue=queue, start_lanes=start_lanes, tasks=list(ts.names),
              include_oracle_goals=include_oracle_goals, time=timing)
  log(f"{level}: {', '.join(f'{k} {tables.truncate1(tables.rate(c)):.1f}' for k, c in cells.items())}"
      f" | mean {tables.level_mean(tables.rate(c) for c in cells.values()):.1f} "
      f"({info['wall_s']:.1f} s)")
  log(profile.format_breakdown(level, timing))
  return cells, info


def _call_rows(idx, cap: int):
  """(rows, rows padded to cap with the last row) of one rollout call."""
  return idx, np.concatenate([idx, np.repeat(idx[-1:], cap - len(idx))])


def evaluate(levels, policy: str = "oracle", checkpoint: str | None = None, *,
             episodes_per_task: int = 200, num_envs: int = 64, out: str | None = None,
             variant: str | None = None, executor: str = "kinematic", paper_size: str | None = None,
             tasks=None, seed: int = EVAL_SEED, log=print, backend: str = "auto",
             queue: int | None = None, start_lanes: int | None = None,
             probe: str | None = None, before_probe=None) -> dict:
  """The protocol over `levels` (names or a spec string); writes tables under `out` if given.
  Each level's info["time"] says where its wall time went (`eval.profile`). probe "tick" (or
  "physics": the executor step too): after the levels, time a tick's parts on one batch of the
  last level, each compiled alone (`eval.profile.probe_tick`; meta["probe"], not in wall_s);
  before_probe(summary) is called first, so a caller can save what finished.
  queue: episodes per env slot per call (`run_level`; None: 4 for the oracle and random policies
  with the physics executor, else 1). start_lanes: slots that may start an episode per step in the
  queue (None: all for the oracle and random, whose carry is free; num_envs // 2 for an agent,
  whose carry is a prompt encoding)."""
  levels = parse_levels(levels) if isinstance(levels, str) else [parse_levels(l)[0] for l in levels]
  variant = variants.check_variant(variant)
  if executor not in EXECUTORS:
    raise ProtocolError(f"unknown executor {executor!r}; valid: {', '.join(EXECUTORS)}")
  if episodes_per_task < 1 or num_envs < 1 or (queue is not None and queue < 1):
    raise ProtocolError("episodes_per_task, num_envs and queue must be >= 1")
  if probe not in PROBES:
    raise ProtocolError(f"unknown probe {probe!r}; valid: {', '.join(map(str, PROBES))}")
  if start_lanes is not None and not 1 <= start_lanes <= num_envs:
    raise ProtocolError(f"start_lanes must be in 1..num_envs={num_envs}; got {start_lanes}")
  if queue is None:  # an agent's slot refill re-runs its prompt encoder (model.start) every step
    from vimajax.rollout_queue import DEFAULT_QUEUE
    queue = DEFAULT_QUEUE if executor == "physics" and not checkpoint else 1
  if start_lanes is None and checkpoint and queue > 1:
    start_lanes = max(1, num_envs // 2)
  method, size = "vima", paper_size or "200M"
  observer = prompt_builder = None
  if checkpoint:
    ag = load_checkpoint(checkpoint)
    method, size = ag["method"], paper_size or ag["size"]
    ex = make_executor(executor, num_envs, backend)
    observer, prompt_builder = agent_io(ag, ex, num_envs, variant)
    like = observer.like()
    factory = lambda ts: pol.model_policy(ag["model"], ag["params"], like, ts.max_steps)
    name = f"{method}-{size}"
  elif policy == "oracle":
    if variant in ("masked_prompt", "corrupted_prompt"):
      log(f"note: the oracle ignores the prompt, so {variant} cannot change its score")
    factory, ex, name = pol.oracle_policy, make_executor(executor, num_envs, backend), "oracle"
  elif policy == "random":
    factory, ex, name = (lambda ts: pol.random_policy()), make_executor(executor, num_envs, backend), "random"
  else:
    raise ProtocolError(f"unknown policy {policy!r}; valid: oracle, random (or --checkpoint DIR)")
  t0 = time.time()
  results, infos = {}, {}
  inc = name == "oracle"
  rts = rollout_taskset(variant)  # one compiled rollout for every level (None: one per level)
  shared = None if rts is None else make_level_runner(
      rts, factory, ex, num_envs=num_envs, queue=queue, observer=observer,
      include_oracle_goals=inc, start_lanes=start_lanes)
  # one worker samples the levels in order, each while the levels before it run (the samplers
  # are per level: their compiles and runs hide behind the previous level's rollouts). Not with
  # MJX-Warp physics on a GPU: Warp captures CUDA graphs inside the rollout, and an XLA call from
  # another thread during a capture aborts the process (H100, 2026-12-17: CUDA_ERROR_STREAM_
  # CAPTURE_UNSUPPORTED, then Warp error 901 in capture_while); there every level is sampled first.
  with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="eval-sample") as pool:
    ahead = {lv: pool.submit(sample_level, lv, tasks, variant, episodes_per_task, num_envs, seed)
             for lv in levels}
    if captures_graphs(ex):
      concurrent.futures.wait(ahead.values())
    for level in levels:
      results[level], infos[level] = run_level(
          level, factory, episodes_per_task=episodes_per_task, num_envs=num_envs,
          variant=variant, executor=ex, observer=observer, prompt_builder=prompt_builder,
          tasks=tasks, seed=seed, log=log, include_oracle_goals=inc, queue=queue,
          start_lanes=start_lanes, runner=shared, sampled=ahead[level])
  meta = dict(policy=name, checkpoint=checkpoint, variant=variant, executor=executor,
              episodes_per_task=episodes_per_task, num_envs=num_envs, queue=queue,
              start_lanes=start_lanes, shared_rollout=rts is not None, seed=seed,
              wall_s=time.time() - t0, levels=infos, device=str(jax.devices()[0]), probe=None,
              title=f"{name} ({executor} executor{', ' + variant if variant else ''})")
  summary = dict(meta=meta, levels=results, means={
      lv: tables.level_mean(tables.rate(c) for c in cells.values()) for lv, cells in results.items()})
  if out:
    summary["files"] = {k: str(v) for k, v in tables.write_tables(results, out, method, size,
                                                                  meta).items()}
  if probe:
    if before_probe is not None:
      before_probe(summary)
    meta["probe"] = _probe(ahead[levels[-1]].result(), rts, factory, ex, observer,
                           prompt_builder, num_envs, inc, probe == "physics", start_lanes)
    log(profile.format_probe(meta["probe"]))
  return summary


def _probe(sampled, rts, factory, executor, observer, prompt_builder, num_envs, inc, physics,
           start_lanes=None):
  """`profile.probe_tick` on the first num_envs episodes of a level's sample (rows padded), on
  the rollout's TaskSet (rts: the shared one; None: the level's)."""
  ts = rts if rts is not None else sampled["ts"]
  _, pad = _call_rows(np.arange(min(num_envs, len(sampled["jobs"]))), num_envs)
  rows = jax.tree.map(lambda x: x[pad], sampled["eps"])
  policy = factory(ts)
  prompts = (prompt_builder(rows, sampled["ts"], sampled["keys"][pad]) if policy.needs_prompt
             else None)
  batch = jax.tree.map(jnp.asarray, rows)
  ex = ro.KinematicExecutor() if executor == "kinematic" else executor
  return profile.probe_tick(ts, policy, ex, observer, batch, prompts,
                            jnp.asarray(sampled["keys"][pad]), include_oracle_goals=inc,
                            physics=physics, start_lanes=start_lanes)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m eval.protocol", description=__doc__.split("\n")[0])
  p.add_argument("--levels", default="L1..L4", help="a range L1..L4 or a list L1,L3")
  g = p.add_mutually_exclusive_group()
  g.add_argument("--checkpoint", default=None, help="a training run directory")
  g.add_argument("--policy", default="oracle", help="oracle | random")
  p.add_argument("--episodes-per-task", type=int, default=200)
  p.add_argument("--num-envs", type=int, default=64)
  p.add_argument("--out", default=None)
  p.add_argument("--variant", default=None, choices=variants.VARIANTS)
  p.add_argument("--executor", default="kinematic", choices=EXECUTORS)
  p.add_argument("--backend", default="auto", choices=("auto", "jax", "warp"),
                 help="physics world: MJX-JAX or MJX-Warp (auto: warp on a GPU)")
  p.add_argument("--paper-size", default=None, help="paper model size shown beside ours")
  p.add_argument("--tasks", default=None, help="comma list: only these tasks of each level")
  p.add_argument("--queue", type=int, default=None,
                 help="episodes per env slot per call (default: 4 with physics, 1 = lockstep)")
  p.add_argument("--start-lanes", type=int, default=None,
                 help="queue: slots that may start an episode per step (default: all; an agent "
                      "num_envs // 2)")
  a = p.parse_args(argv)
  try:
    s = evaluate(a.levels, a.policy, a.checkpoint, episodes_per_task=a.episodes_per_task,
                 num_envs=a.num_envs, out=a.out, variant=a.variant, executor=a.executor,
                 paper_size=a.paper_size, tasks=a.tasks.split(",") if a.tasks else None,
                 backend=a.backend, queue=a.queue, start_lanes=a.start_lanes,
                 log=lambda m: print(m, flush=True))
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  print(json.dumps(dict(means=s["means"], wall_s=round(s["meta"]["wall_s"], 1),
                        files=s.get("files")), indent=2))
  return 0


if __name__ == "__main__":
  sys.exit(main())
