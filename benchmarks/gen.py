"""Generation throughput: successful episodes/s of `vimajax.gen` (oracle rollout, rendering, object
views and zarr writing) at several batch sizes, with a profile split.

    python -m benchmarks.gen --num-envs 512,4096,16384 --max-seconds 240          # GPU (warp)
    python -m benchmarks.gen --backend warp --num-envs 4 --max-seconds 300 --tasks rotate  # CPU smoke

Per batch size N and queue Q (`--queue`, episodes per env slot per call; each pair with its own
source, i.e. compiled programs and warp buffers for N):
1. warm-up: one source call of N mixed-task requests, one per env slot (compile + run; the program
   is the one for N x Q requests, which ends when its last episode does) -> `compile_s`; with
   --oracle-split, the same episodes through a kinematic-executor rollout (oracle + task checks,
   no physics; one more compile) -> `oracle_only_s`, so physics ~ rollout - oracle_only_s;
2. a real `gen.generate` run (fresh directory, same source, compiled programs reused) sized to
   ~`batches` source calls and stopped at 80% of what is left of its share of the budget ->
   `batch_s` (mean source call) and `episodes_per_s` = episodes COMMITTED to the zarr
   store / wall time, and the run's profile: source rollout (oracle + physics), render (frames,
   prompt assets, device object views), source host work, writer-thread time (pack + zarr), and
   the time the generator waited for the writers. With --split-render (warp) each render chunk
   runs as two programs, frames then object views, timed apart (source_render_device_render_s,
   source_render_device_views_s); that serialises the chunk pipeline, so its ep/s is not the
   default's (use it for the split only).
The budget (`--max-seconds`, all sizes) is split over the sizes still to run (each size compiles
its own programs: list the most important size first); a size is skipped only when less than 30 s
are left. Rows are appended as each size finishes and --json is rewritten after every size. Rows go to benchmarks/results.csv (`--no-record` to
only print); `--json` writes everything measured.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time

from vimajax.headless import default_gl

default_gl()  # before mujoco is imported: egl, osmesa or off

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import results

if not jax.config.jax_compilation_cache_dir:  # programs of the same shape are shared across runs
  jax.config.update("jax_compilation_cache_dir",
                    os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache"))
from vimajax import gen
from vimajax.data import schema
from vimajax.sim_render import SPLIT_ENV


def _requests(tasks, partition, n, seed, start=0):
  """n requests spread over the tasks (attempt streams from `start`)."""
  return [schema.EpisodeRequest(tasks[i % len(tasks)], partition, start + i // len(tasks), seed)
          for i in range(n)]


def _timed(fn, *a):
  t = time.perf_counter()
  out = fn(*a)
  return out, time.perf_counter() - t


def oracle_only_s(src, requests) -> float:
  """Steady seconds of the kinematic-executor oracle rollout of the same batch (no physics)."""
  from vimajax import rollout as R
  from vimajax.policy import oracle_policy
  from vimajax.tasks import episode_key
  level = requests[0].level
  names = tuple(sorted({r.task for r in requests}, key=schema.TASK_NAMES.index))
  ts = R.TaskSet(names, level, bonus_steps=0, construction_limit=False)
  roll = R.make_rollout(ts, oracle_policy(ts), R.KinematicExecutor(), include_oracle_goals=True)
  keys = jnp.stack([episode_key(r.task, level, r.attempt, r.seed) for r in requests])
  tids = jnp.asarray([ts.task_id(r.task) for r in requests], jnp.int32)
  eps = R.make_sampler(ts)(keys, tids)
  jax.block_until_ready(roll(eps, None, keys))
  _, dt = _timed(lambda: jax.block_until_ready(roll(eps, None, keys)))
  return dt


def bench_size(n, *, tasks, partition, backend, executor, store_rgb, budget_s, batches, root,
               record, oracle_split=False, min_task_success=0.5, seed=0, queue=None,
               write_procs=0) -> dict:
  t_start = time.time()
  cfg = schema.DataConfig(store_rgb=store_rgb)
  src = gen.make_source("sim", cfg, n, backend, executor, queue)
  cap = src.capacity  # requests per source call: n env slots x the source's queue
  # one request per slot: the same compiled program as a full call, without waiting for Q rounds
  reqs = _requests(tasks, gen.canonical_partition(partition), n, seed, start=10_000_000)
  raw, compile_s = _timed(src.generate, reqs)  # compile + one batch
  ok = np.asarray(raw["success"], bool)
  del raw
  seen = {t: [o for o, r in zip(ok, reqs) if r.task == t] for t in tasks}
  rate = {t: float(np.mean(v)) for t, v in seen.items() if v}  # n < len(tasks): some unseen, kept
  # A task whose oracle (almost) never succeeds would stall the interleaved shards (slot j holds
  # task j % n_tasks): measure without it and report it.
  excluded = {t: r for t, r in rate.items() if r < min_task_success}
  tasks = [t for t in tasks if t not in excluded]
  if excluded:
    print(f"[gen n={n}] excluded (warm-up success < {min_task_success}): {excluded}", flush=True)
  if not tasks:
    raise RuntimeError(f"no task reached success {min_task_success} in the warm-up: {rate}")
  kept = [rate[t] for t in tasks if t in rate]
  succ = float(np.mean(kept)) if kept else min_task_success
  oracle_s = float("nan")
  if oracle_split:
    try:
      oracle_s = oracle_only_s(src, reqs)
    except Exception as e:  # noqa: BLE001 -- a diagnostic; the benchmark goes on without it
      print(f"[gen n={n}] oracle-only timing failed: {type(e).__name__}: {e}", file=sys.stderr)
  left = budget_s - (time.time() - t_start)
  per_task = max(1, math.floor(cap * batches * max(succ, 0.05) * 0.9 / len(tasks)))
  out = os.path.join(root, f"n{n}")
  shutil.rmtree(out, ignore_errors=True)
  src.timings.clear()
  summ = gen.generate(out, tasks=",".join(tasks), episodes_per_task=per_task, partition=partition,
                      seed=seed, num_envs=n, backend=backend, source="sim", store_rgb=store_rgb,
                      shard_size=max(32, min(256, cap // 16)), progress=False, log=lambda *a: None,
                      executor=executor, source_obj=src, max_seconds=max(1.0, 0.8 * left),
                      write_procs=write_procs)
  run = summ["this_run"]
  eps = run["committed_episodes"] / run["wall_s"]
  prof = run["profile"]
  batch_s = prof["source_s"] / max(1, prof.get("source_batches", 1))
  cfg_row = dict(tasks=len(tasks), excluded=sorted(excluded), partition=partition,
                 split_render=os.environ.get(SPLIT_ENV, "") not in ("", "0"),
                 executor=src.executor, store_rgb=store_rgb, queue=getattr(src, "queue", 1),
                 capacity=cap,
                 per_task=per_task, complete=summ["complete"], shard_size=max(32, min(256, cap // 16)),
                 bytes_per_episode=summ["bytes_per_episode"], writers=prof["writers"],
                 write_procs=prof["write_procs"])
  row = dict(num_envs=n, queue=getattr(src, "queue", 1), capacity=cap, backend=src.impl,
             executor=src.executor, episodes_per_s=eps,
             committed=run["committed_episodes"], wall_s=run["wall_s"], compile_s=compile_s,
             batch_s=batch_s, batch_success=succ, oracle_only_s=oracle_s,
             profile=prof, bytes_per_episode=summ["bytes_per_episode"], complete=summ["complete"],
             per_task=per_task, warmup_success=rate, excluded=excluded)
  if record:
    b = src.impl
    results.append("gen", "successful_episodes_per_s", eps, "ep/s", backend=b, num_envs=n,
                   config=cfg_row)
    results.append("gen", "compile_s", compile_s, "s", backend=b, num_envs=n, config=cfg_row)
    results.append("gen", "source_batch_s", batch_s, "s", backend=b, num_envs=n, config=cfg_row)
    if oracle_split:
      results.append("gen", "oracle_only_batch_s", oracle_s, "s", backend=b, num_envs=n,
                     config=cfg_row)
    for k in ("source_rollout_s", "source_render_s", "source_host_s", "write_busy_s",
              "write_pack_s", "write_store_s",
              "write_wait_s", "source_rollout_sample_s", "source_rollout_fetch_s",
              "source_render_prep_s", "source_render_dispatch_s", "source_render_device_s",
              "source_render_fetch_s", "source_render_copy_s", "source_render_device_render_s",
              "source_render_device_views_s"):
      if k in prof:
        results.append("gen", f"profile_{k}", prof[k], "s", backend=b, num_envs=n, config=cfg_row)
  print(f"[gen n={n} queue={getattr(src, 'queue', 1)}] {eps:.2f} successful ep/s ({run['committed_episodes']} committed in "
        f"{run['wall_s']:.1f} s); compile {compile_s:.1f} s, batch {batch_s:.2f} s "
        f"(oracle-only {oracle_s:.2f} s), success {succ:.3f}; profile {prof}", flush=True)
  src.close()
  shutil.rmtree(out, ignore_errors=True)
  return row


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m benchmarks.gen", description=__doc__.split("\n")[0])
  p.add_argument("--num-envs", default="512,4096,16384", help="comma-separated batch sizes")
  p.add_argument("--tasks", default="all")
  p.add_argument("--partition", default="train")
  p.add_argument("--backend", default="auto", choices=gen.BACKENDS)
  p.add_argument("--executor", default="auto", choices=gen.EXECUTORS)
  p.add_argument("--no-rgb", dest="store_rgb", action="store_false", help="do not store RGB frames")
  p.add_argument("--queue", default="auto",
                 help="episodes per env slot per source call, comma-separated to compare (each "
                      "size runs every value; 'auto': the source's default, 1: lockstep)")
  p.add_argument("--max-seconds", type=float, default=240.0, help="wall budget for all sizes")
  p.add_argument("--batches", type=int, default=3, help="source calls per measured run (at most)")
  p.add_argument("--out-root", default=None, help="where the measured datasets go (then deleted)")
  p.add_argument("--oracle-split", action="store_true",
                 help="also time a kinematic-executor rollout of the batch (one more compile)")
  p.add_argument("--split-render", action="store_true",
                 help="warp: run each render chunk as two programs (frames, then object views) "
                      "and time them apart (profile source_render_device_render_s / "
                      "_device_views_s); serialises the chunk pipeline, so ep/s is lower")
  p.add_argument("--min-task-success", type=float, default=0.5,
                 help="leave out (and report) tasks below this warm-up success rate")
  p.add_argument("--write-procs", type=int, default=0,
                 help="worker processes that encode and write the shards (vimajax.gen --write-procs)")
  p.add_argument("--no-record", dest="record", action="store_false")
  p.add_argument("--json", default=None, help="write all measurements to this JSON file")
  a = p.parse_args(argv)
  try:
    sizes = [int(x) for x in a.num_envs.split(",") if x]
    queues = [None if q == "auto" else int(q) for q in a.queue.split(",") if q]
    if not queues or any(q is not None and q < 1 for q in queues):
      raise ValueError(f"--queue needs 'auto' or integers >= 1, got {a.queue!r}")
    tasks = gen.resolve_tasks(a.tasks, a.partition)
  except (ValueError, gen.GenError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if a.split_render:  # read when a source builds its renderer (sim_render.WarpItems)
    os.environ[SPLIT_ENV] = "1"
  root = a.out_root or tempfile.mkdtemp(prefix="vimajax-bench-gen-")
  t0, rows = time.time(), []
  runs = [(n, q) for n in sizes for q in queues]
  for i, (n, q) in enumerate(runs):
    left = a.max_seconds - (time.time() - t0)
    share = left / (len(runs) - i)
    if left < 30:  # a size that overruns is cut by the caller's hard limit; finished rows stay
      rows.append(dict(num_envs=n, queue=q, skipped=f"budget: {left:.0f} s left"))
      print(f"[gen n={n} queue={q}] skipped ({left:.0f} s of the budget left)", flush=True)
      continue
    try:
      rows.append(bench_size(n, tasks=tasks, partition=a.partition, backend=a.backend,
                             executor=a.executor, store_rgb=a.store_rgb,
                             budget_s=max(share, left if i == len(runs) - 1 else share),
                             batches=a.batches, root=root, record=a.record,
                             oracle_split=a.oracle_split,
                             min_task_success=a.min_task_success, queue=q,
                             write_procs=a.write_procs))
    except Exception as e:  # noqa: BLE001 -- report and go on with the next size
      import traceback
      traceback.print_exc()
      rows.append(dict(num_envs=n, queue=q, error=f"{type(e).__name__}: {e}"))
    import gc
    gc.collect()  # the previous size's programs and warp buffers
    if a.json:  # after every size: a stage killed by its time limit keeps what finished
      with open(a.json, "w") as f:
        json.dump(dict(device=results.device_name(), tasks=tasks, store_rgb=a.store_rgb,
                       wall_s=time.time() - t0, rows=rows, partial=True), f, indent=1, default=float)
  info = dict(device=results.device_name(), versions=results.versions(), tasks=tasks,
              store_rgb=a.store_rgb, wall_s=time.time() - t0, rows=rows)
  if a.json:
    with open(a.json, "w") as f:
      json.dump(info, f, indent=1, default=float)
  print(json.dumps(info, indent=1, default=float))
  if a.out_root is None:
    shutil.rmtree(root, ignore_errors=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
