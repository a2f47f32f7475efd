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
"""
from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from eval import tables, variants
from vimajax import policy as pol
from vimajax import rollout as ro
from vimajax.tasks import PARTITIONS, episode_key

EVAL_LEVELS = ("L1", "L2", "L3", "L4")
EVAL_SEED = 2023
MAX_ATTEMPTS = 10
ROLLOUT_STREAM = 1000  # the attempt index whose key drives the rollout (policy / oracle draws)
EXECUTORS = ("kinematic", "physics")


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


def eval_key(task: str, level: str, episode: int, attempt: int = 0, seed: int = EVAL_SEED):
  return jax.random.fold_in(episode_key(task, level, episode, seed), attempt)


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


def _sample_level(ts, sampler, names, per_task, num_envs, seed):
  """Episodes of every (task, e) with retries -> (episode pytree [N] on host, keys [N], ok [N])."""
  jobs = [(n, e) for n in names for e in range(per_task)]
  attempt = np.zeros(len(jobs), np.int32)
  ok = np.zeros(len(jobs), bool)
  eps = None
  for a in range(MAX_ATTEMPTS):
    todo = np.flatnonzero(~ok)
    if not len(todo):
      break
    for s in range(0, len(todo), num_envs):
      idx = todo[s:s + num_envs]
      pad = np.concatenate([idx, np.repeat(idx[-1:], num_envs - len(idx))])
      keys = _keys([jobs[i] for i in pad], ts.level, a, seed)
      tids = jnp.asarray([ts.task_id(jobs[i][0]) for i in pad], jnp.int32)
      out = jax.device_get(sampler(keys, tids))
      if eps is None:
        eps = jax.tree.map(lambda x: np.zeros((len(jobs),) + x.shape[1:], x.dtype), out)
      good = np.asarray(out.ok)[:len(idx)]
      put = idx[good]
      eps = jax.tree.map(lambda d, x: _set(d, put, x[:len(idx)][good]), eps, out)
      ok[put], attempt[put] = True, a
  keys = np.asarray(_keys(jobs, ts.level, ROLLOUT_STREAM, seed))
  return jobs, eps, keys, ok, attempt


def _keys(jobs, level, attempt, seed):
  """Raw keys uint32 [len(jobs), 2] of (task, episode) jobs (one vmapped fold_in per task)."""
  out = np.zeros((len(jobs), 2), np.uint32)
  for name in dict.fromkeys(j[0] for j in jobs):
    sel = np.asarray([j[0] == name for j in jobs])
    ep = jnp.asarray([j[1] for j in jobs if j[0] == name], jnp.int32)
    out[sel] = np.asarray(jax.vmap(lambda e: eval_key(name, level, e, attempt, seed))(ep))
  return jnp.asarray(out)


def _set(dst, idx, val):
  dst[idx] = val
  return dst


@functools.lru_cache(maxsize=32)
def _level_sampler(level: str, tasks: tuple[str, ...] | None, variant: str | None):
  """(TaskSet, variant notes, jitted sampler) of a level, kept so that repeated runs of a level
  (several checkpoints, tests) reuse the traced and compiled sampler."""
  ts, notes = level_taskset(level, tasks, variant)
  return ts, notes, ro.make_sampler(ts)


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
              start_lanes: int | None = None, runner=None) -> tuple[dict, dict]:
  """One level -> ({task: cell}, info). policy_factory(taskset) -> Policy; prompt_builder(episodes,
  taskset, keys) -> PromptObs [B] for policies that need a prompt. include_oracle_goals: goal
  updates also test the oracle-only goals (tasks 04/05), as in data generation; the oracle needs it
  (spec 7.4: with them skipped, a moved conflict distractor's goal is never removed). queue > 1:
  calls of num_envs x queue episodes through the num_envs slots of `vimajax.rollout_queue` (the
  same episodes as lockstep batches, without waiting for each batch's slowest env); start_lanes:
  at most this many slots start an episode per step (`rollout_queue.queued_rollout`; None: all).
  runner: (policy, run) from `make_level_runner` to reuse across levels (None: built here on the
  level's TaskSet)."""
  t0 = time.time()
  ts, notes, sampler = _level_sampler(level, tuple(tasks) if tasks else None, variant)
  jobs, eps, keys, ok, attempt = _sample_level(ts, sampler, ts.names, episodes_per_task, num_envs,
                                               seed)
  t_sample = time.time() - t0
  policy, run = runner or make_level_runner(ts, policy_factory, executor, num_envs=num_envs,
                                             queue=queue, observer=observer,
                                             include_oracle_goals=include_oracle_goals,
                                             start_lanes=start_lanes)
  n, cap = len(jobs), num_envs * queue
  succ, steps, trunc = np.zeros(n, bool), np.zeros(n, np.int32), np.zeros(n, bool)
  for s in range(0, n, cap):
    idx = np.arange(s, min(s + cap, n))
    pad = np.concatenate([idx, np.repeat(idx[-1:], cap - len(idx))])
    batch = jax.tree.map(lambda x: jnp.asarray(x[pad]), eps)
    prompts = prompt_builder(batch, ts, keys[pad]) if policy.needs_prompt else None
    rec = jax.device_get(run(batch, prompts, jnp.asarray(keys[pad]), len(idx)))
    m = len(idx)
    succ[idx] = np.asarray(rec.final_success)[:m] & ok[idx]
    steps[idx] = np.asarray(rec.steps)[:m]
    trunc[idx] = np.asarray(rec.truncated)[:m]
  cells = {}
  for name in ts.names:
    sel = np.asarray([j[0] == name for j in jobs])
    cells[name] = dict(success=int(succ[sel].sum()), episodes=int(sel.sum()),
                       truncated=int(trunc[sel].sum()), unsampled=int((~ok[sel]).sum()),
                       retried=int((attempt[sel] > 0).sum()),
                       mean_steps=float(steps[sel & ok].mean()) if (sel & ok).any() else None)
    if notes:
      cells[name]["variant"] = notes[name]
  info = dict(wall_s=time.time() - t0, sample_s=t_sample, max_steps=ts.max_steps,
              num_envs=num_envs, queue=queue, start_lanes=start_lanes, tasks=list(ts.names),
              include_oracle_goals=include_oracle_goals)
  log(f"{level}: {', '.join(f'{k} {tables.truncate1(tables.rate(c)):.1f}' for k, c in cells.items())}"
      f" | mean {tables.level_mean(tables.rate(c) for c in cells.values()):.1f} "
      f"({info['wall_s']:.1f} s)")
  return cells, info


def evaluate(levels, policy: str = "oracle", checkpoint: str | None = None, *,
             episodes_per_task: int = 200, num_envs: int = 64, out: str | None = None,
             variant: str | None = None, executor: str = "kinematic", paper_size: str | None = None,
             tasks=None, seed: int = EVAL_SEED, log=print, backend: str = "auto",
             queue: int | None = None, start_lanes: int | None = None) -> dict:
  """The protocol over `levels` (names or a spec string); writes tables under `out` if given.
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
    ex = _executor(executor, num_envs, backend)
    observer, prompt_builder = agent_io(ag, ex, num_envs, variant)
    like = observer.like()
    factory = lambda ts: pol.model_policy(ag["model"], ag["params"], like, ts.max_steps)
    name = f"{method}-{size}"
  elif policy == "oracle":
    if variant in ("masked_prompt", "corrupted_prompt"):
      log(f"note: the oracle ignores the prompt, so {variant} cannot change its score")
    factory, ex, name = pol.oracle_policy, _executor(executor, num_envs, backend), "oracle"
  elif policy == "random":
    factory, ex, name = (lambda ts: pol.random_policy()), _executor(executor, num_envs, backend), "random"
  else:
    raise ProtocolError(f"unknown policy {policy!r}; valid: oracle, random (or --checkpoint DIR)")
  t0 = time.time()
  results, infos = {}, {}
  inc = name == "oracle"
  rts = rollout_taskset(variant)  # one compiled rollout for every level (None: one per level)
  shared = None if rts is None else make_level_runner(
      rts, factory, ex, num_envs=num_envs, queue=queue, observer=observer,
      include_oracle_goals=inc, start_lanes=start_lanes)
  for level in levels:
    results[level], infos[level] = run_level(
        level, factory, episodes_per_task=episodes_per_task, num_envs=num_envs, variant=variant,
        executor=ex, observer=observer, prompt_builder=prompt_builder, tasks=tasks, seed=seed,
        log=log, include_oracle_goals=inc, queue=queue, start_lanes=start_lanes, runner=shared)
  meta = dict(policy=name, checkpoint=checkpoint, variant=variant, executor=executor,
              episodes_per_task=episodes_per_task, num_envs=num_envs, queue=queue,
              start_lanes=start_lanes, shared_rollout=rts is not None, seed=seed,
              wall_s=time.time() - t0, levels=infos, device=str(jax.devices()[0]),
              title=f"{name} ({executor} executor{', ' + variant if variant else ''})")
  summary = dict(meta=meta, levels=results, means={
      lv: tables.level_mean(tables.rate(c) for c in cells.values()) for lv, cells in results.items()})
  if out:
    summary["files"] = {k: str(v) for k, v in tables.write_tables(results, out, method, size,
                                                                  meta).items()}
  return summary


def _executor(name, num_envs: int, backend: str = "auto"):
  """"kinematic", or a PhysicsExecutor on a world for `num_envs` worlds (backend auto: MJX-Warp
  on a GPU, else MJX-JAX; warp sizes its shared contact buffer for the batch)."""
  if name == "kinematic":
    return "kinematic"
  from vimajax.sim_source import resolve_impl
  from vimajax.world import World, WorldConfig
  impl = resolve_impl(backend)
  return ro.PhysicsExecutor(World(WorldConfig(impl=impl, num_envs=num_envs if impl == "warp" else 1)))


# ------------------------------------------------------------------------------ learned agents
def load_checkpoint(run_dir) -> dict:
  """A training run directory (config.json + checkpoints/{best,latest}) -> model, params and the
  input spec it was trained with (obs/prompt slots, objects/frames, tokenizer)."""
  import ml_collections
  import orbax.checkpoint as ocp
  from train import input_pipeline, train_lib
  run = Path(run_dir)
  if not (run / "config.json").is_file():
    raise ProtocolError(f"{run} has no config.json (expected a train.bc workdir)")
  cfg = ml_collections.ConfigDict(json.loads((run / "config.json").read_text()))
  mc, model, _ = train_lib.build_model(cfg)
  params = None
  for sub in ("best", "latest"):
    mgr = ocp.CheckpointManager((run / "checkpoints" / sub).absolute())
    step = mgr.latest_step()
    if step is not None:
      state = mgr.restore(step, args=ocp.args.StandardRestore())
      params = state["params"] if isinstance(state, dict) else state.params
      break
  if params is None:
    raise ProtocolError(f"no checkpoint under {run / 'checkpoints'} (best or latest)")
  spec = input_pipeline.make_spec(cfg, mc)
  tok = input_pipeline.tokenizer_for(cfg.lm.name, cfg.lm.path)
  return dict(model=model, params=params, spec=spec, tokenizer=tok, method=mc.model, size=mc.size,
              lm_name=cfg.lm.name)


def agent_io(ag: dict, executor, num_envs: int, variant: str | None):
  """-> (observer for the rollout, prompt_builder(episodes, taskset, keys) -> PromptObs [B])."""
  from vimajax.world import World, WorldConfig
  spec = ag["spec"]
  if isinstance(executor, ro.PhysicsExecutor):
    world = executor.world
  else:
    world = World(WorldConfig())
  if world.config.impl == "warp":  # GPU: observations and prompt images by the warp ray tracer
    from vimajax.data.schema import DataConfig
    from vimajax.render import WarpRenderer
    from vimajax.sim_render import WarpItems
    observer = pol.WarpObserver(WarpRenderer(world, num_envs), spec.obs_slots, spec.objects,
                                spec.frames)
    prompts_obs = pol.ItemsObserver(WarpItems(world, num_envs, DataConfig()), spec.objects,
                                    spec.frames)
  else:
    cpu = pol.CpuObserver(world, spec.obs_slots, spec.objects, spec.frames)
    observer = prompts_obs = cpu
  transform = variants.prompt_transform(variant, ag["lm_name"])

  def prompt_builder(episodes, ts, keys):
    p = pol.build_prompts(episodes, ts, ag["tokenizer"], prompts_obs,
                          max_items=spec.max_prompt_items,
                          prompt_slots=spec.prompt_slots, transform=transform, keys=keys)
    return jax.tree.map(jnp.asarray, p)

  return observer, prompt_builder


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
