"""`HostBuffers`: host arrays that a batch-producing loop reuses once nothing references them.

The simulator source's renderer (`vimajax.sim_render.WarpItems`) fills an estimated ~18 GB of
frame and segmentation arrays per 16,384-episode call with RGB stored (~4.5 image pairs of 256 KB
per episode, not counted on the device). Fresh arrays each call pay a first-touch page fault per
page: the copy into them took 12.2 s per call on the H200 host (session 22), ~1.5 GB/s at that
estimate. On the dev CPU (`benchmarks.host_copy`, 2.15 GB per call) the copy into fresh arrays ran
at 0.16 GB/s on the first call and 3.4 GB/s after, into reused buffers at 6.0 GB/s.

Reuse is safe by construction: a buffer is handed out again only when its reference count shows
that no array (view or derived view; numpy points every view's `base` at the owner) still uses
it, so a batch that writer threads are still reading keeps its buffers.
"""
from __future__ import annotations

import sys

import numpy as np

# references to a free buffer while `take` looks at it: the pool's list and getrefcount's argument
_FREE_REFS = 2


class HostBuffers:
  """take(shape, dtype) -> an uninitialised array of that shape, a view of the smallest free pooled
  buffer (same dtype and row shape) with at least as many rows (leading axis), else of a new one
  with `headroom` x the rows; when none fits and `spare` or more of that kind are free, the largest
  free one is dropped first."""

  def __init__(self, spare: int = 2, headroom: float = 1.25):
    self._bufs: dict[tuple, list[np.ndarray]] = {}
    self.spare, self.headroom = spare, headroom
    self.allocated = 0  # buffers allocated so far (reuse shows as take calls without allocation)

  def take(self, shape: tuple, dtype) -> np.ndarray:
    dtype, shape = np.dtype(dtype), tuple(int(s) for s in shape)
    bufs = self._bufs.setdefault((dtype.str, shape[1:]), [])
    free = [i for i in range(len(bufs)) if sys.getrefcount(bufs[i]) <= _FREE_REFS]
    fits = [i for i in free if bufs[i].shape[0] >= shape[0]]
    if fits:
      return bufs[min(fits, key=lambda i: bufs[i].shape[0])][:shape[0]]
    if len(free) >= self.spare:  # none fits: drop the largest unused one to make room
      del bufs[max(free, key=lambda i: bufs[i].shape[0])]
    rows = max(shape[0], int(np.ceil(shape[0] * self.headroom)))
    bufs.append(np.empty((rows,) + shape[1:], dtype))
    self.allocated += 1
    return bufs[-1][:shape[0]]
