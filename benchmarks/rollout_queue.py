"""Oracle rollout throughput, lockstep batches against the episode queue (`vimajax.rollout_queue`).

    python -m benchmarks.rollout_queue --num-envs 4096 --queue 4            # GPU (MJX-Warp)
    python -m benchmarks.rollout_queue --num-envs 4 --queue 4 --tasks rotate,rearrange  # CPU

The same R = num_envs x queue mixed-task requests (data-generation mode, physics executor) run
(a) in lockstep, R / num_envs calls of `rollout.make_rollout`, and (b) in one call of the queued
rollout through num_envs slots. After a warm-up call of each (compile), one timed run of each;
the Records are checked to be equal on every executed step. No rendering or writing: this is the
rollout phase of `vimajax.gen`. Rows (`rollout_queue` / `oracle_episodes_per_s`, one per mode,
and `speedup`) go to benchmarks/results.csv (`--no-record` to only print).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MJX_WARP_ENABLED", "true")

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import results

if not jax.config.jax_compilation_cache_dir:
  jax.config.update("jax_compilation_cache_dir",
                    os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache"))


def _records_equal(a, b) -> bool:
  acted = np.asarray(b.acted)
  same = all(np.array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
             for f in ("acted", "success", "failure", "obj_pos", "obj_quat", "final_success",
                       "steps", "limit"))
  return same and all(np.array_equal(np.asarray(x)[acted], np.asarray(y)[acted])
                      for x, y in zip(jax.tree.leaves(a.action), jax.tree.leaves(b.action)))


def run(num_envs: int, queue: int, tasks, level: str, impl: str, seed: int, record: bool) -> dict:
  from vimajax import rollout as R
  from vimajax import rollout_queue as Q
  from vimajax.policy import oracle_policy
  from vimajax.tasks import episode_key
  from vimajax.world import World, WorldConfig
  n_req = num_envs * queue
  ts = R.TaskSet(tasks, level, bonus_steps=0, construction_limit=False)
  world = World(WorldConfig(impl=impl, num_envs=num_envs if impl == "warp" else 1))
  ex, pol = R.PhysicsExecutor(world), oracle_policy(ts)
  names = [tasks[i % len(tasks)] for i in range(n_req)]
  keys = jnp.stack([episode_key(t, level, seed + i // len(tasks)) for i, t in enumerate(names)])
  tids = np.asarray([ts.task_id(t) for t in names], np.int32)
  eps = R.make_sampler(ts)(keys, jnp.asarray(tids))
  lock = R.make_rollout(ts, pol, ex, include_oracle_goals=True)
  queued = Q.make_queued_rollout(ts, pol, ex, num_envs=num_envs, include_oracle_goals=True)
  chunk = lambda t, i: jax.tree.map(lambda x: x[i * num_envs:(i + 1) * num_envs], t)

  def lockstep():
    parts = [lock(chunk(eps, i), None, keys[i * num_envs:(i + 1) * num_envs]) for i in range(queue)]
    return jax.block_until_ready(jax.tree.map(lambda *x: jnp.concatenate(x), *parts))

  def queue_run():
    return jax.block_until_ready(queued(eps, None, keys, jnp.int32(n_req)))

  out = {}
  for mode, fn in (("lockstep", lockstep), ("queue", queue_run)):
    t = time.perf_counter()
    fn()
    out[f"{mode}_compile_s"] = time.perf_counter() - t
    t = time.perf_counter()
    rec = fn()
    out[f"{mode}_s"] = time.perf_counter() - t
    out[mode] = rec
  ok = np.asarray(eps.ok)
  steps = np.asarray(out["queue"].steps)[ok]
  row = dict(num_envs=num_envs, queue=queue, requests=n_req, tasks=len(tasks), impl=impl,
             equal=_records_equal(out["queue"], out["lockstep"]),
             success=float(np.asarray(out["queue"].final_success)[ok].mean()),
             steps_mean=float(steps.mean()), steps_max=int(steps.max()),
             lockstep_s=out["lockstep_s"], queue_s=out["queue_s"],
             lockstep_compile_s=out["lockstep_compile_s"], queue_compile_s=out["queue_compile_s"])
  row["lockstep_eps"] = n_req / row["lockstep_s"]
  row["queue_eps"] = n_req / row["queue_s"]
  row["speedup"] = row["lockstep_s"] / row["queue_s"]
  if record:
    cfg = {k: row[k] for k in ("queue", "requests", "tasks", "impl", "equal", "success",
                               "steps_mean", "steps_max")}
    for mode in ("lockstep", "queue"):
      results.append("rollout_queue", "oracle_episodes_per_s", row[f"{mode}_eps"], "ep/s",
                     backend=impl, num_envs=num_envs, config=dict(cfg, mode=mode))
    results.append("rollout_queue", "speedup", row["speedup"], "x", backend=impl,
                   num_envs=num_envs, config=cfg)
  return row


def main(argv=None) -> int:
  from vimajax import gen
  p = argparse.ArgumentParser(prog="python -m benchmarks.rollout_queue",
                              description=__doc__.split("\n")[0])
  p.add_argument("--num-envs", type=int, default=4096)
  p.add_argument("--queue", type=int, default=4, help="episodes per env slot (requests = N x Q)")
  p.add_argument("--tasks", default="all", help="'all' (the partition's tasks) or names")
  p.add_argument("--partition", default="train")
  p.add_argument("--impl", default="warp", choices=("warp", "jax"))
  p.add_argument("--seed", type=int, default=20_000_000, help="first attempt index per task")
  p.add_argument("--no-record", dest="record", action="store_false")
  p.add_argument("--choice-file", default=None,
                 help="write the faster queue (this --queue if the queue was faster and equal, "
                      "else 1) to this file; gpu_suite's later stages read it")
  a = p.parse_args(argv)
  try:
    tasks = gen.resolve_tasks(a.tasks, a.partition)
    if a.num_envs < 1 or a.queue < 1:
      raise ValueError("--num-envs and --queue must be >= 1")
  except (ValueError, gen.GenError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  level = gen.canonical_partition(a.partition)
  from vimajax.data import schema
  level = schema.PARTITION_LEVELS[level]
  row = run(a.num_envs, a.queue, tuple(tasks), level, a.impl, a.seed, a.record)
  print(f"[rollout_queue] {results.device_name()} N={a.num_envs} Q={a.queue} ({row['requests']} "
        f"episodes, {row['tasks']} tasks, steps mean {row['steps_mean']:.2f} max "
        f"{row['steps_max']}): lockstep {row['lockstep_s']:.2f} s ({row['lockstep_eps']:.1f} ep/s), "
        f"queue {row['queue_s']:.2f} s ({row['queue_eps']:.1f} ep/s), speedup "
        f"{row['speedup']:.2f}x, equal={row['equal']}; compile {row['lockstep_compile_s']:.0f} / "
        f"{row['queue_compile_s']:.0f} s", flush=True)
  if a.choice_file:
    with open(a.choice_file, "w") as f:
      f.write(f"{a.queue if row['equal'] and row['speedup'] > 1 else 1}\n")
  return 0 if row["equal"] else 1


if __name__ == "__main__":
  sys.exit(main())
