"""What a source call spends on its rendered chunks on the host, and what the writers then pay to
read an episode's rows back, for the three ways `sim_render.WarpItems` has held its outputs:

  fresh   copy each chunk into new batch arrays every call (until session 22)
  reused  copy into the same arrays every call (session 22's HostBuffers)
  chunks  keep the fetched chunk arrays as they are, as `per_episode.ChunkRows` (session 23)

    python -m benchmarks.host_copy --items 8192 --chunk 2048 --calls 3   # any machine

Per call: `items` image pairs (front + top, 128 x 256, RGB + segmentation, one source call's
images) arriving as chunks of `chunk` rows, each a new array as `jax.device_get` returns them, in
item order (the renderer groups items by mode, which keeps an episode's frames consecutive, and
the copies index rows by item number as there). The writer side: every
episode's rows (`--rows` per episode, consecutive items) gathered into a reused slot as
`data.pack` does. Prints GB/s per call and appends rows (`<variant>_gb_per_s`: source-side, the
median over the calls after the first; `<variant>_gather_gb_per_s`) to benchmarks/results.csv
unless --no-record. The fetch itself (new pages written by the transfer) is the same for all
three and is not timed here.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np

from benchmarks import results
from vimajax.per_episode import ChunkRows, take_rows

V, H, W = 2, 128, 256
VARIANTS = ("fresh", "reused", "chunks")


def fetched_chunks(items, chunk, order):
  """New arrays per chunk, as a fetch returns them (pages touched once here, by the 'transfer');
  the row of item i holds i % 251 (seg) and 3 i % 251 (rgb), so outputs show where rows went."""
  out = []
  for s in range(0, items, chunk):
    ids = order[s:s + chunk]
    seg = np.empty((len(ids), V, H, W), np.uint8)
    seg[...] = (ids % 251).astype(np.uint8)[:, None, None, None]
    rgb = np.empty((len(ids), V, H, W, 3), np.uint8)
    rgb[...] = (3 * ids % 251).astype(np.uint8)[:, None, None, None, None]
    out.append((seg, rgb))
  return out


def one_call(variant, items, chunk, order, held):
  """Seconds to turn this call's fetched chunks into its outputs; the outputs (seg, rgb)."""
  got = fetched_chunks(items, chunk, order)
  t = time.perf_counter()
  if variant == "chunks":
    c, j = np.empty(items, np.int64), np.empty(items, np.int64)
    for n, s in enumerate(range(0, items, chunk)):
      c[order[s:s + chunk]], j[order[s:s + chunk]] = n, np.arange(len(got[n][0]))
    out = (ChunkRows([g[0] for g in got], c, j, (V, H, W), np.uint8),
           ChunkRows([g[1] for g in got], c, j, (V, H, W, 3), np.uint8))
  else:
    if variant == "reused" and held is not None:
      seg, rgb = held
    else:
      seg, rgb = np.empty((items, V, H, W), np.uint8), np.empty((items, V, H, W, 3), np.uint8)
    for n, s in enumerate(range(0, items, chunk)):
      ch = order[s:s + chunk]
      seg[ch], rgb[ch] = got[n]
    out = (seg, rgb)
  return time.perf_counter() - t, out


def gather_s(outputs, items, rows):
  """Seconds for the writers' reads: every episode's consecutive rows into one reused slot."""
  slots = [np.empty((rows,) + x.shape[1:], x.dtype) for x in outputs]
  t = time.perf_counter()
  for s in range(0, items - rows + 1, rows):
    idx = np.arange(s, s + rows)
    for x, slot in zip(outputs, slots):
      take_rows(x, idx, slot)
  return time.perf_counter() - t


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
  p.add_argument("--items", type=int, default=8192, help="image pairs per call")
  p.add_argument("--chunk", type=int, default=2048, help="rows per rendered chunk")
  p.add_argument("--rows", type=int, default=5, help="image pairs per episode (writer side)")
  p.add_argument("--calls", type=int, default=3, help="calls per variant (>= 2)")
  p.add_argument("--no-record", action="store_true")
  a = p.parse_args(argv)
  if a.items < 1 or a.chunk < 1 or a.calls < 2 or not 1 <= a.rows <= a.items:
    print("error: --items and --chunk must be >= 1, --calls >= 2, 1 <= --rows <= --items",
          file=sys.stderr)
    return 2
  gb = a.items * V * H * W * 4 / 1e9
  order = np.arange(a.items)
  rates, gathers = {}, {}
  for name in VARIANTS:
    rs, held = [], None
    for _ in range(a.calls):
      dt, held = one_call(name, a.items, a.chunk, order, held if name == "reused" else None)
      rs.append(gb / max(dt, 1e-9))
    gathers[name] = gb / max(gather_s(held, a.items, a.rows), 1e-9)
    del held  # the batch is done with (written), as in gen once its shards are recorded
    rates[name] = rs
    print(f"{name}: {gb:.2f} GB per call, source side " + ", ".join(f"{r:.2f}" for r in rs) +
          f" GB/s; writers' gather {gathers[name]:.2f} GB/s")
  if not a.no_record:
    cfg = dict(items=a.items, chunk=a.chunk, calls=a.calls, rows=a.rows)
    for name, rs in rates.items():
      results.append("host_copy", f"{name}_gb_per_s", statistics.median(rs[1:]), "GB/s", config=cfg)
      results.append("host_copy", f"{name}_gather_gb_per_s", gathers[name], "GB/s", config=cfg)
  return 0


if __name__ == "__main__":
  sys.exit(main())
