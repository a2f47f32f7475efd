"""Generate a demonstration dataset: `python -m vimajax.gen [flags]` (no flags: data/vima-small).

  python -m vimajax.gen --num-envs 512 [--tasks all|a,b] [--episodes-per-task N] [--partition train]
      [--out DIR] [--seed S] [--backend auto|jax|warp] [--source auto|sim|synthetic] [--no-rgb]
      [--executor auto|kinematic|physics] [--queue Q]

Backends: jax (MJX-JAX world, CPU renderer), warp (MJX-Warp world + WarpRenderer, the GPU path; it
also runs on a CPU with warp-lang), auto (warp on a GPU, else jax).

Episodes are a pure function of (task, partition, attempt, seed): each task has its own stream of
attempts 0, 1, 2, ...; failed attempts are counted and discarded, and the task's first N successful
attempts are its episodes, whatever the batch size. A source call takes num_envs x queue requests
(the simulator queues Q episodes per env slot with physics, `vimajax.rollout_queue`); neither
changes the episodes. Dataset slot j holds success j // n_tasks of task j % n_tasks, and shard s
holds slots [s * shard_size, (s + 1) * shard_size). Rerunning with the
same arguments after a kill continues from the last committed shard and redoes identical work; other
arguments against an existing directory are an error. See vimajax/data/store.py for the format.
"""
from __future__ import annotations

import argparse
import collections
import concurrent.futures
import importlib
import importlib.util
import json
import math
import platform
import sys
import threading
import time
from pathlib import Path

import numpy as np

from vimajax.data import pack, schema, store
from vimajax.data.synthetic import SyntheticSource

DEFAULT_OUT = "data/vima-small"
BACKENDS = ("auto", "jax", "warp")
SOURCES = ("auto", "sim", "synthetic")
# The simulator source: SIM_HOOK[0].SIM_HOOK[1](cfg, num_envs, backend, executor, queue) ->
# schema.EpisodeSource (executor, queue: None for its defaults).
SIM_HOOK = ("vimajax.sim_source", "make_episode_source")


class GenError(ValueError):
  """Bad generation arguments."""


def valid_task_names() -> tuple[str, ...]:
  """Task names from the registry (`vimajax.tasks.ALL_TASKS`) when it exists, else spec §0.2."""
  try:
    tasks = importlib.import_module("vimajax.tasks")
    all_tasks = getattr(tasks, "ALL_TASKS")
  except (ImportError, AttributeError):
    return schema.TASK_NAMES
  names = [t if isinstance(t, str) else getattr(t, "name", str(t)) for t in all_tasks]
  return tuple(names)


def canonical_partition(name: str) -> str:
  """Spec partition name (vima-bench §5.2); the level names L1..L4 are accepted as aliases."""
  name = schema.PARTITION_ALIASES.get(name, name)
  if name not in schema.PARTITION_TASKS:
    valid = list(schema.PARTITIONS) + list(schema.PARTITION_ALIASES)
    raise GenError(f"unknown partition {name!r}; valid: {', '.join(valid)}")
  return name


def resolve_tasks(spec: str, partition: str) -> list[str]:
  """'all' -> the partition's tasks; 'a,b' -> validated names, in the given order."""
  partition = canonical_partition(partition)
  in_partition = schema.PARTITION_TASKS[partition]
  if spec == "all":
    return list(in_partition)
  names = [s.strip() for s in spec.split(",") if s.strip()]
  valid = valid_task_names()
  for n in names:
    if n not in valid:
      raise GenError(f"unknown task {n!r}; valid task names: {', '.join(valid)} (or 'all')")
    if n not in in_partition:
      raise GenError(f"task {n!r} is not in partition {partition!r}; its tasks: {', '.join(in_partition)}")
  if len(set(names)) != len(names) or not names:
    raise GenError(f"--tasks must list distinct task names, got {spec!r}")
  return names


EXECUTORS = ("auto", "kinematic", "physics")


def make_source(name: str, cfg: schema.DataConfig, num_envs: int, backend: str,
                executor: str = "auto", queue: int | None = None) -> schema.EpisodeSource:
  """The episode source `name`; queue: the simulator's episodes per env slot per call (None:
  its default; `vimajax.sim_source.default_queue`)."""
  if backend not in BACKENDS:
    raise GenError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
  if name not in SOURCES:
    raise GenError(f"unknown source {name!r}; valid: {', '.join(SOURCES)}")
  if executor not in EXECUTORS:
    raise GenError(f"unknown executor {executor!r}; valid: {', '.join(EXECUTORS)}")
  if name in ("auto", "sim"):
    try:
      factory, why = _sim_factory()
    except Exception as e:  # noqa: BLE001 -- 'auto' reports a broken simulator and falls back
      if name == "sim":
        raise
      factory, why = None, f"importing it failed: {type(e).__name__}: {e}"
    if factory is not None:
      return factory(cfg, num_envs, backend, None if executor == "auto" else executor, queue)
    if name == "sim":
      raise GenError(f"--source sim is unavailable: {why}; use --source synthetic for test data")
    print(f"vimajax.gen: simulator source unavailable ({why})", file=sys.stderr)
  return SyntheticSource(cfg, num_envs, backend)


def _sim_factory():
  """(factory, None) for the simulator source named by SIM_HOOK, or (None, reason)."""
  module, attr = SIM_HOOK
  if importlib.util.find_spec(module) is None:
    return None, f"no module {module}"
  mod = importlib.import_module(module)
  factory = getattr(mod, attr, None)
  if factory is None:
    return None, f"{module} has no {attr}(cfg, num_envs, backend) yet"
  return factory, None


def _versions() -> dict:
  import zarr
  out = {"python": platform.python_version(), "numpy": np.__version__, "zarr": zarr.__version__}
  try:
    from importlib.metadata import version
    out["vimajax"] = version("vimajax")
  except Exception:  # noqa: BLE001 -- an uninstalled checkout has no metadata
    out["vimajax"] = "unknown"
  return out


class _Plan:
  """Slot order of the dataset: slot j = (tasks[j % n], success j // n)."""

  def __init__(self, tasks, per_task, shard_size):
    self.tasks, self.per_task, self.shard_size = tasks, per_task, shard_size
    self.total = len(tasks) * per_task
    self.num_shards = math.ceil(self.total / shard_size)

  def slot(self, j):
    return self.tasks[j % len(self.tasks)], j // len(self.tasks)

  def shard_slots(self, s):
    return range(s * self.shard_size, min((s + 1) * self.shard_size, self.total))


def _allocate(need, tried, succeeded, next_attempt, capacity, tasks, partition, seed):
  """Requests for this round: per task, enough consecutive attempts for its need at its success rate."""
  want = {}
  for t in tasks:
    if need[t]:
      p = (succeeded[t] + 9) / (tried[t] + 10)
      want[t] = math.ceil(need[t] / p) + 1
  total = sum(want.values())
  if total > capacity:
    want = {t: max(1, w * capacity // total) for t, w in want.items()}
    while sum(want.values()) > capacity:
      big = max(want, key=lambda t: (want[t], t))
      want[big] -= 1
  return [schema.EpisodeRequest(t, partition, next_attempt[t] + i, seed)
          for t in tasks if want.get(t) for i in range(want[t])]


def generate(out: str | Path = DEFAULT_OUT, *, tasks: str = "all", episodes_per_task: int = 4,
             partition: str = "train", seed: int = 0, num_envs: int = 16, backend: str = "auto",
             source: str = "auto", store_rgb: bool = True, shard_size: int = 32,
             progress: bool = True, log=print, executor: str = "auto",
             source_obj: schema.EpisodeSource | None = None,
             max_seconds: float | None = None, writers: int | None = None,
             queue: int | None = None) -> dict:
  """Generate (or resume) a dataset in `out`; returns the summary dict (also in summary.json).

  source_obj: an already built source (benchmarks reuse its compiled programs; its name must match
  `source`'s). max_seconds: stop after the source call that passes this wall time, with every found
  shard committed; the dataset stays incomplete (complete False) and a rerun resumes it.
  writers: threads packing and writing shards (default min(16, cores - 1)). queue: episodes per env
  slot per source call (None: the source's default); a call takes num_envs x queue requests. The
  episodes do not depend on num_envs or queue, so a rerun may change them and still resume."""
  if episodes_per_task < 1 or num_envs < 1 or shard_size < 1 or (queue is not None and queue < 1):
    raise GenError("episodes_per_task, num_envs, shard_size and queue must be >= 1")
  partition = canonical_partition(partition)
  task_list = resolve_tasks(tasks, partition)
  cfg = schema.DataConfig(store_rgb=store_rgb)
  if source_obj is not None and source_obj.num_envs < num_envs:
    raise GenError(f"source_obj has num_envs={source_obj.num_envs} < {num_envs}")
  src = source_obj if source_obj is not None else make_source(source, cfg, num_envs, backend,
                                                              executor, queue)
  if src.synthetic:
    log(f"vimajax.gen: using the SYNTHETIC test source ({src.name}): episodes are fake, not simulated")
  identity = {"tasks": task_list, "partition": partition, "episodes_per_task": episodes_per_task,
              "seed": seed, "source": src.name, "shard_size": shard_size, "config": cfg.to_json()}
  root = Path(out)
  plan = _Plan(task_list, episodes_per_task, shard_size)
  with store.dataset_lock(root):
    if (root / store.MANIFEST).exists():
      manifest = store.read_manifest(root)
      if manifest["identity"] != identity:
        diff = [f"{k}: existing {manifest['identity'].get(k)!r} vs requested {identity.get(k)!r}"
                for k in identity if manifest["identity"].get(k) != identity[k]]
        raise GenError(f"{root} holds a dataset made with other arguments ({'; '.join(diff)}); "
                       "rerun with the same arguments to resume, or choose another --out")
      if manifest["complete"] and (root / store.SUMMARY).exists():
        log(f"vimajax.gen: {root} is already complete ({manifest['num_episodes']} episodes)")
        return json.loads((root / store.SUMMARY).read_text())
    else:
      manifest = store.new_manifest(identity, cfg, _versions())
    removed = store.clean_debris(root, manifest)
    if removed:
      log(f"vimajax.gen: removed uncommitted {', '.join(removed)}")
    manifest["runs"].append({"num_envs": num_envs, "backend": backend, "capacity": src.capacity,
                             "started": time.time(),
                             "resumed_at_shard": len(manifest["shards"])})
    store.write_json_atomic(root / store.MANIFEST, manifest)
    return _run(root, manifest, plan, src, cfg, partition, seed, src.capacity, progress, log,
                max_seconds, writers)


class _Committer:
  """Packs and writes shards on a pool of threads (overlapping generation) and records them in the
  manifest strictly in shard order: a shard written but not yet recorded when the run dies is
  debris, removed on resume (store.clean_debris)."""

  def __init__(self, root, manifest, cfg, workers=None):
    import os
    self.root, self.manifest, self.cfg = root, manifest, cfg
    self.workers = workers or max(1, min(16, (os.cpu_count() or 2) - 1))
    self.pool = concurrent.futures.ThreadPoolExecutor(self.workers, thread_name_prefix="commit")
    self.pending = collections.deque()
    self.buffers = threading.local()  # per writer thread: the arrays of its last shard
    self.busy_s = 0.0  # summed worker time packing + writing
    self.wait_s = 0.0  # time the generator waited for the writers

  def _write(self, s, refs):
    t0 = time.perf_counter()
    # each thread refills its last shard's arrays: no fresh ~4 MB per episode to page-fault
    arrays = pack.pack_shard(refs, self.cfg, out=getattr(self.buffers, "arrays", None))
    self.buffers.arrays = arrays
    entry = store.write_shard(self.root, s, arrays)
    return entry, time.perf_counter() - t0

  def _record(self, fut, counts, state):
    entry, busy = fut.result()  # re-raises a writer error
    self.busy_s += busy
    entry["counts"], entry["state"] = counts, state
    m = self.manifest
    m["shards"].append(entry)
    m["counts"] = {t: v["kept"] for t, v in state.items()}
    m["failed"] = {t: v["failed"] for t, v in state.items()}
    m["num_episodes"] = sum(m["counts"].values())

  def _record_ready(self, keep):
    """Record the finished shards at the head of the queue, waiting for the oldest while more than
    `keep` are pending, then rewrite the manifest once for all of them (its rewrite grows with the
    shard count: ~30 ms at 340 shards of 13 tasks, dev CPU)."""
    recorded = 0
    try:
      while self.pending and (len(self.pending) > keep or self.pending[0][0].done()):
        self._record(*self.pending.popleft())
        recorded += 1
    finally:
      if recorded:
        store.write_json_atomic(self.root / store.MANIFEST, self.manifest)

  def submit(self, s, refs, counts, state):
    t0 = time.perf_counter()
    self._record_ready(keep=2 * self.workers - 1)  # bounds memory: at most 2 x workers in flight
    self.wait_s += time.perf_counter() - t0
    self.pending.append((self.pool.submit(self._write, s, refs), counts, state))

  def close(self):
    t0 = time.perf_counter()
    try:
      while self.pending:
        self._record_ready(keep=len(self.pending) - 1)
    finally:
      for fut, _, _ in self.pending:
        fut.cancel()
      self.pool.shutdown(wait=True)
      self.wait_s += time.perf_counter() - t0


def _run(root, manifest, plan, src, cfg, partition, seed, capacity, progress, log, max_seconds=None,
         writers=None):
  from tqdm import tqdm
  tasks = plan.tasks
  last = manifest["shards"][-1]["state"] if manifest["shards"] else {}
  gen_k = {t: last.get(t, {}).get("kept", 0) for t in tasks}
  next_attempt = {t: last.get(t, {}).get("next_attempt", 0) for t in tasks}
  found = {t: {} for t in tasks}  # k -> packed episode (not yet committed)
  succ_attempt = {t: {} for t in tasks}
  tried = {t: 0 for t in tasks}
  succeeded = {t: 0 for t in tasks}
  s = len(manifest["shards"])
  committed = sum(x["num_episodes"] for x in manifest["shards"])
  t0, new_eps, failed_run = time.time(), 0, 0
  bar = tqdm(total=plan.total, initial=committed, unit="ep", disable=not progress,
             desc="vimajax.gen", dynamic_ncols=True, file=sys.stderr)

  committer = _Committer(root, manifest, cfg, writers)
  gen_s, tried_run = 0.0, 0

  def postfix():
    parts = [f"{schema.TASK_NAMES.index(t) + 1:02d}:{gen_k[t]}" for t in tasks]
    return " ".join(parts) + f" failed:{failed_run}"

  try:
    while s < plan.num_shards:
      slots = plan.shard_slots(s)
      if all(plan.slot(j)[1] in found[plan.slot(j)[0]] for j in slots):
        refs = [found[t].pop(k) for t, k in map(plan.slot, slots)]
        kept = {t: 0 for t in tasks}
        for j in range(slots.stop):
          kept[plan.slot(j)[0]] += 1
        state = {}
        for t in tasks:
          prev = last.get(t, {"kept": 0, "next_attempt": 0})
          cursor = succ_attempt[t][kept[t] - 1] + 1 if kept[t] > prev["kept"] else prev["next_attempt"]
          state[t] = {"kept": kept[t], "next_attempt": cursor, "failed": cursor - kept[t]}
        last = state
        counts = {t: sum(1 for j in slots if plan.slot(j)[0] == t) for t in tasks}
        committer.submit(s, refs, counts, state)
        s += 1
        continue
      if max_seconds is not None and tried_run and time.time() - t0 > max_seconds:
        break  # every shard complete so far is committed (the branch above runs first)
      need, j = {t: 0 for t in tasks}, slots.start
      while j < plan.total:  # look ahead whole shards until the batch can be filled
        t, k = plan.slot(j)
        need[t] += k >= gen_k[t]
        j += 1
        if j % plan.shard_size == 0 and sum(need.values()) >= capacity:
          break
      for t in tasks:  # successes already found beyond the window are not needed again
        need[t] = max(0, min(need[t], plan.per_task - gen_k[t]))
      requests = _allocate(need, tried, succeeded, next_attempt, capacity, tasks, partition, seed)
      for t in tasks:
        if tried[t] > 50 * plan.per_task + 1000 and succeeded[t] * 20 < tried[t]:
          raise GenError(f"task {t}: only {succeeded[t]} successes in {tried[t]} attempts; giving up")
      t_gen = time.perf_counter()
      raw = src.generate(requests)
      gen_s += time.perf_counter() - t_gen
      tried_run += 1
      for b, req in enumerate(requests):
        t = req.task
        next_attempt[t] = req.attempt + 1
        tried[t] += 1
        ok = bool(raw["success"][b])
        succeeded[t] += ok
        failed_run += (not ok) and gen_k[t] < plan.per_task  # surplus attempts are not failures
        if ok and gen_k[t] < plan.per_task:
          found[t][gen_k[t]] = (raw, b, req, gen_k[t])  # packed by the committer
          succ_attempt[t][gen_k[t]] = req.attempt
          gen_k[t] += 1
          new_eps += 1
          bar.update(1)
      bar.set_postfix_str(postfix())
  finally:
    committer.close()
  bar.close()
  wall = time.time() - t0
  complete = s >= plan.num_shards
  manifest["complete"] = complete
  store.write_json_atomic(root / store.MANIFEST, manifest)
  size = sum(x["bytes"] for x in manifest["shards"])
  summary = {
      "out": str(root), "complete": complete, "source": src.name, "synthetic": src.synthetic,
      "partition": partition, "seed": seed, "tasks": tasks, "num_episodes": manifest["num_episodes"],
      "counts": manifest["counts"], "failed": manifest["failed"],
      "this_run": {"new_episodes": new_eps,
                   "committed_episodes": manifest["num_episodes"] - committed, "attempts": sum(tried.values()), "failed": failed_run,
                   "wall_s": round(wall, 3),
                   "episodes_per_s": round(new_eps / wall, 3) if wall > 0 else None,
                   "num_envs": src.num_envs, "capacity": capacity, "backend": src.backend,
                   "profile": _profile(src, gen_s, committer)},
      "num_shards": len(manifest["shards"]), "bytes": size,
      "bytes_per_episode": size // max(1, manifest["num_episodes"]),
  }
  store.write_json_atomic(root / store.SUMMARY, summary)
  log(f"vimajax.gen: {summary['num_episodes']} episodes ({sum(manifest['failed'].values())} failed "
      f"attempts discarded) in {root}, {size / 2**20:.1f} MiB; this run {new_eps} new episodes in "
      f"{wall:.1f} s ({summary['this_run']['episodes_per_s']} ep/s), source={src.name}"
      + (" (SYNTHETIC)" if src.synthetic else ""))
  return summary


def _profile(src, gen_s, committer) -> dict:
  """Seconds per phase of this run: source calls (and the source's own split when it keeps one),
  summed writer-thread time (pack + zarr), and time the generator waited for the writers."""
  out = {"source_s": round(gen_s, 3), "write_busy_s": round(committer.busy_s, 3),
         "write_wait_s": round(committer.wait_s, 3), "writers": committer.workers}
  for k, v in getattr(src, "timings", {}).items():
    out[f"source_{k}" + ("" if k == "batches" else "_s")] = round(v, 3)
  return out


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m vimajax.gen", description=__doc__.split("\n")[0])
  p.add_argument("--num-envs", type=int, default=16, help="episodes per source call (batch size)")
  p.add_argument("--tasks", default="all", help="'all' (the partition's tasks) or comma-separated names")
  p.add_argument("--episodes-per-task", type=int, default=4)
  p.add_argument("--partition", default="train",
                 help=f"one of {', '.join(schema.PARTITIONS)} (or L1..L4)")
  p.add_argument("--out", default=DEFAULT_OUT)
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--backend", default="auto", choices=BACKENDS)
  p.add_argument("--source", default="auto", choices=SOURCES,
                 help="auto: the simulator when available, else the synthetic test source")
  p.add_argument("--executor", default="auto", choices=EXECUTORS,
                 help="simulator executor (auto: physics on warp / a GPU, else kinematic)")
  p.add_argument("--queue", type=int, default=None,
                 help="episodes per env slot per call (default: 4 with physics, capped at 16384 "
                      "per call; 1 = lockstep batches)")
  p.add_argument("--no-rgb", dest="store_rgb", action="store_false", help="do not store RGB frames")
  p.add_argument("--shard-size", type=int, default=32, help="episodes per shard (commit unit)")
  p.add_argument("--no-progress", dest="progress", action="store_false")
  a = p.parse_args(argv)
  try:
    generate(a.out, tasks=a.tasks, episodes_per_task=a.episodes_per_task, partition=a.partition,
             seed=a.seed, num_envs=a.num_envs, backend=a.backend, source=a.source,
             store_rgb=a.store_rgb, shard_size=a.shard_size, progress=a.progress,
             executor=a.executor, queue=a.queue)
  except (GenError, store.DatasetError, schema.SchemaError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
