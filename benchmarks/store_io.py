"""The dataset's write and read speed on the host: the gen writer's `pack_shard` + `write_shard` per
episode, and the reader's `episode()` / `read_batch()` per episode for the fields a VIMA model
reads (object crops and boxes) and those an image baseline reads (RGB frames), directly from the
shard files (`vimajax.data.shard_file`) and through zarr.

    python -m benchmarks.store_io --episodes-per-task 20 --shard-size 32   # any machine, ~1 min

The episodes come from the synthetic source (`vimajax.data.synthetic`: the stored shapes, RGB
frames stored, 1-4 steps each; its padding, ~4 frames of 17 and ~2 assets of 8 used, is like the
simulator's). Reads are in a seeded random order, with every shard cached (`warm`: small fields and
shard indexes) and with the caches cleared before each `episode()` and before the `read_batch()`
(`cold`: what random access over a dataset of thousands of shards meets). Prints ms per episode and
appends rows to benchmarks/results.csv unless --no-record.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks import results

OBJECT_FIELDS = ("num_steps", "obj_crop", "obj_bbox", "obj_mask", "asset_crop", "asset_bbox",
                 "asset_obj_mask", "action_bins")
FRAME_FIELDS = ("num_steps", "rgb", "asset_rgb", "action_bins")


def write_ms(root: Path, shard_size: int, reps: int) -> tuple[float, float]:
  """(pack, write) ms per episode of one synthetic shard, median over reps (arrays reused)."""
  from vimajax.data import pack, schema, store
  from vimajax.data.synthetic import SyntheticSource
  cfg = schema.DataConfig()
  tasks = schema.PARTITION_TASKS["train"]
  reqs = [schema.EpisodeRequest(tasks[i % len(tasks)], "train", i, 0)
          for i in range(2 * shard_size)]
  raw = SyntheticSource(cfg, len(reqs)).generate(reqs)
  refs = [(raw, b, r, b) for b, r in enumerate(reqs) if raw["success"][b]][:shard_size]
  arrays, packs, writes = None, [], []
  for rep in range(reps + 1):  # the first fills the caches (layout, page faults)
    t = time.perf_counter()
    arrays = pack.pack_shard(refs, cfg, out=arrays)
    t1 = time.perf_counter()
    store.write_shard(root, rep, arrays)
    t2 = time.perf_counter()
    if rep:
      packs.append(t1 - t)
      writes.append(t2 - t1)
  n = len(refs)
  return 1e3 * float(np.median(packs)) / n, 1e3 * float(np.median(writes)) / n


def read_ms(root: Path, fields, direct: bool, warm: bool, count: int, seed: int) -> dict:
  """ms per episode of episode() and of read_batch() over `count` random episodes; warm: every
  shard cached first, else the caches are cleared before each read (a shard never seen)."""
  from vimajax.data import open_dataset, store
  shards = len(store.read_manifest(root)["shards"])
  ds = open_dataset(root, cache_shards=shards, direct=direct)
  idx = np.random.default_rng(seed).permutation(len(ds))[:count]
  if warm:
    ds.read_batch(np.arange(len(ds)), fields=fields)  # every shard's small fields and index
  dt = 0.0
  for i in idx:
    if not warm:
      ds.clear_caches()
    t = time.perf_counter()
    ds.episode(int(i), fields=fields, trim=False, decode=False)
    dt += time.perf_counter() - t
  if not warm:
    ds.clear_caches()
  t = time.perf_counter()
  ds.read_batch(idx, fields=fields)
  t_batch = time.perf_counter() - t
  return {"episode": 1e3 * dt / len(idx), "read_batch": 1e3 * t_batch / len(idx)}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--episodes-per-task", type=int, default=20)
  p.add_argument("--shard-size", type=int, default=32)
  p.add_argument("--reads", type=int, default=128, help="episodes read per measurement")
  p.add_argument("--write-reps", type=int, default=3)
  p.add_argument("--out", default="", help="dataset directory (default: a temporary one)")
  p.add_argument("--no-record", action="store_true")
  a = p.parse_args(argv)
  if a.episodes_per_task < 1 or a.shard_size < 1 or a.reads < 1 or a.write_reps < 1:
    print("error: --episodes-per-task, --shard-size, --reads and --write-reps must be >= 1",
          file=sys.stderr)
    return 2
  from vimajax import gen
  with tempfile.TemporaryDirectory(prefix="vimajax-store-io-") as tmp:
    root = Path(a.out) if a.out else Path(tmp) / "ds"
    summary = gen.generate(out=root, episodes_per_task=a.episodes_per_task, num_envs=64,
                           source="synthetic", shard_size=a.shard_size, progress=False,
                           log=lambda *_: None)
    n_eps, n_shards = summary["num_episodes"], summary["num_shards"]
    print(f"dataset: {n_eps} synthetic episodes in {n_shards} shards of {a.shard_size}, "
          f"{summary['bytes_per_episode'] / 1e3:.1f} KB per episode on disk")
    (Path(tmp) / "w").mkdir()
    pack_ms, write_ms_ = write_ms(Path(tmp) / "w", a.shard_size, a.write_reps)
    print(f"writer: pack {pack_ms:.2f} + write {write_ms_:.2f} ms per episode")
    rows = [("writer_pack_ms_per_episode", pack_ms, {}),
            ("writer_write_ms_per_episode", write_ms_, {})]
    for fset, fields in (("objects", OBJECT_FIELDS), ("frames", FRAME_FIELDS)):
      for cache in ("warm", "cold"):
        for direct in (True, False):
          ms = read_ms(root, fields, direct, cache == "warm", min(a.reads, n_eps), seed=0)
          via = "direct" if direct else "zarr"
          print(f"read {fset:7s} {cache} {via:6s}: episode() {ms['episode']:.2f}, "
                f"read_batch() {ms['read_batch']:.2f} ms per episode")
          for k, v in ms.items():
            rows.append((f"read_{fset}_{cache}_{via}_{k}_ms_per_episode", v, {}))
  if not a.no_record:
    cfg = dict(episodes_per_task=a.episodes_per_task, shard_size=a.shard_size, reads=a.reads,
               source="synthetic", store_rgb=True)
    for metric, value, extra in rows:
      results.append("store_io", metric, value, "ms", config={**cfg, **extra})
  return 0


if __name__ == "__main__":
  sys.exit(main())
