"""Copying rendered chunks into a source batch's host arrays: fresh arrays each call (what
`sim_render.WarpItems` allocated until session 22) against `vimajax.host_buffers.HostBuffers`.

    python -m benchmarks.host_copy --items 8192 --chunk 2048 --calls 3   # any machine

Per call: `items` image pairs (front + top, 128 x 256, RGB + segmentation, the batch arrays of one
source call) filled from chunks of `chunk` rows with the renderer's fancy-index copies. The first
touch of fresh pages is what a fresh array pays each call; the pool pays it on its first call only.
Prints GB/s per call for both and appends rows (`fresh_gb_per_s`, `pooled_gb_per_s`, the medians
over the calls after the first) to benchmarks/results.csv unless --no-record.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from benchmarks import results
from vimajax.host_buffers import HostBuffers

V, H, W = 2, 128, 256


def one_call(alloc, src_seg, src_rgb, items, chunk):
  seg = alloc((items, V, H, W), np.uint8)
  rgb = alloc((items, V, H, W, 3), np.uint8)
  t = time.perf_counter()
  order = np.random.default_rng(0).permutation(items)  # chunks are not contiguous rows
  for s in range(0, items, chunk):
    ch = order[s:s + chunk]
    seg[ch] = src_seg[:len(ch)]
    rgb[ch] = src_rgb[:len(ch)]
  dt = time.perf_counter() - t
  return (seg.nbytes + rgb.nbytes) / dt / 1e9, (seg, rgb)


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--items", type=int, default=8192, help="image pairs per call")
  p.add_argument("--chunk", type=int, default=2048, help="rows per rendered chunk")
  p.add_argument("--calls", type=int, default=3, help="calls per variant (>= 2)")
  p.add_argument("--no-record", action="store_true")
  a = p.parse_args(argv)
  if a.items < 1 or a.chunk < 1 or a.calls < 2:
    print("error: --items and --chunk must be >= 1, --calls >= 2", file=sys.stderr)
    return 2
  src_seg = np.ones((a.chunk, V, H, W), np.uint8)
  src_rgb = np.full((a.chunk, V, H, W, 3), 7, np.uint8)
  gb = a.items * V * H * W * 4 / 1e9
  rates = {}
  pool = HostBuffers()
  for name, alloc in (("fresh", lambda s, d: np.zeros(s, d)), ("pooled", pool.take)):
    rs = []
    for _ in range(a.calls):
      r, held = one_call(alloc, src_seg, src_rgb, a.items, a.chunk)
      del held  # the batch is done with (written), as in gen once its shards are recorded
      rs.append(r)
    rates[name] = rs
    print(f"{name}: {gb:.2f} GB per call, " + ", ".join(f"{r:.2f}" for r in rs) + " GB/s")
  print(f"pool allocations: {pool.allocated} for {a.calls} calls of 2 arrays")
  if not a.no_record:
    cfg = dict(items=a.items, chunk=a.chunk, calls=a.calls)
    for name, rs in rates.items():
      results.append("host_copy", f"{name}_gb_per_s", statistics.median(rs[1:]), "GB/s",
                     config=cfg)
  return 0


if __name__ == "__main__":
  sys.exit(main())
