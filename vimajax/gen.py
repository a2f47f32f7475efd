"""Generate a demonstration dataset: `python -m vimajax.gen [flags]` (no flags: data/vima-small).

  python -m vimajax.gen --num-envs 512 [--tasks all|a,b] [--episodes-per-task N] [--partition train]
      [--out DIR] [--seed S] [--backend auto|jax|warp] [--source auto|sim|synthetic] [--no-rgb]
      [--executor auto|kinematic|physics] [--queue Q] [--write-procs N]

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

The code: argument names and their checks in `vimajax.gen_spec`, the generation loop in
`vimajax.gen_loop`, the shard writer in `vimajax.gen_commit`; this module re-exports their names.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from vimajax.data import schema, store
from vimajax.data.synthetic import SyntheticSource
from vimajax.gen_commit import (  # noqa: F401
    _Committer, check_shared_room, check_write_procs, default_writers)
from vimajax.gen_loop import _Plan, _allocate, _profile, _run  # noqa: F401
from vimajax.gen_spec import (  # noqa: F401
    BACKENDS, EXECUTORS, SOURCES, GenError, canonical_partition, resolve_tasks, valid_task_names)

DEFAULT_OUT = "data/vima-small"
# The simulator source: SIM_HOOK[0].SIM_HOOK[1](cfg, num_envs, backend, executor, queue) ->
# schema.EpisodeSource (executor, queue: None for its defaults).
SIM_HOOK = ("vimajax.sim_source", "make_episode_source")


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


def _revision() -> str:
  """The checkout's git commit ("+dirty" with uncommitted changes), else "unknown"."""
  here = Path(__file__).resolve().parent.parent
  try:
    sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                         timeout=10).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                           capture_output=True, text=True, timeout=10).stdout.strip()
  except (OSError, subprocess.SubprocessError):
    return "unknown"
  return f"{sha}{'+dirty' if dirty else ''}" if sha else "unknown"


def _versions() -> dict:
  import zarr
  out = {"python": platform.python_version(), "numpy": np.__version__, "zarr": zarr.__version__}
  try:
    from importlib.metadata import version
    out["vimajax"] = version("vimajax")
  except Exception:  # noqa: BLE001 -- an uninstalled checkout has no metadata
    out["vimajax"] = "unknown"
  return out


def generate(out: str | Path = DEFAULT_OUT, *, tasks: str = "all", episodes_per_task: int = 4,
             partition: str = "train", seed: int = 0, num_envs: int = 16, backend: str = "auto",
             source: str = "auto", store_rgb: bool = True, shard_size: int = 32,
             progress: bool = True, log=print, executor: str = "auto",
             source_obj: schema.EpisodeSource | None = None,
             max_seconds: float | None = None, writers: int | None = None,
             queue: int | None = None, write_procs: int = 0) -> dict:
  """Generate (or resume) a dataset in `out`; returns the summary dict (also in summary.json).

  source_obj: an already built source (benchmarks reuse its compiled programs; its name must match
  `source`'s). max_seconds: stop after the source call that passes this wall time, with every found
  shard committed; the dataset stays incomplete (complete False) and a rerun resumes it.
  writers: threads packing and writing shards (default min(16, cores - 1)). queue: episodes per env
  slot per source call (None: the source's default); a call takes num_envs x queue requests. The
  episodes do not depend on num_envs or queue, so a rerun may change them and still resume.
  write_procs: worker processes encoding and writing the packed shards (0: the writer threads;
  `vimajax.write_procs`); the files are the same either way."""
  if episodes_per_task < 1 or num_envs < 1 or shard_size < 1 or (queue is not None and queue < 1):
    raise GenError("episodes_per_task, num_envs, shard_size and queue must be >= 1")
  check_write_procs(write_procs)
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
    if write_procs:  # before the source's first call (its compile), not at the first shard
      check_shared_room(cfg, min(shard_size, plan.total), writers or default_writers())
    revision = _revision()
    earlier = sorted({r.get("revision", "unknown") for r in manifest["runs"]} - {revision})
    if earlier:
      log(f"vimajax.gen: resuming {root}, begun by revision(s) {', '.join(earlier)}, with "
          f"{revision}: episodes from a changed generator mix with the earlier ones")
    removed = store.clean_debris(root, manifest)
    if removed:
      log(f"vimajax.gen: removed uncommitted {', '.join(removed)}")
    manifest["runs"].append({"num_envs": num_envs, "backend": backend, "capacity": src.capacity,
                             "revision": revision,
                             "started": time.time(),
                             "resumed_at_shard": len(manifest["shards"])})
    store.write_json_atomic(root / store.MANIFEST, manifest)
    return _run(root, manifest, plan, src, cfg, partition, seed, src.capacity, progress, log,
                max_seconds, writers, write_procs)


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
  p.add_argument("--write-procs", type=int, default=0,
                 help="worker processes that encode and write the shards (0: the writer threads)")
  p.add_argument("--no-progress", dest="progress", action="store_false")
  a = p.parse_args(argv)
  try:
    generate(a.out, tasks=a.tasks, episodes_per_task=a.episodes_per_task, partition=a.partition,
             seed=a.seed, num_envs=a.num_envs, backend=a.backend, source=a.source,
             store_rgb=a.store_rgb, shard_size=a.shard_size, progress=a.progress,
             executor=a.executor, queue=a.queue, write_procs=a.write_procs)
  except (GenError, store.DatasetError, schema.SchemaError) as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  return 0


if __name__ == "__main__":
  sys.exit(main())
