"""`PerEpisode`: an image field of a simulator-source batch, padded per episode on access.

The source (`vimajax.sim_source`) keeps only the frames and assets each episode uses; this view
makes them look like the stacked, padded array the writer expects without holding it in memory.
Moved out of `vimajax.sim_source`, which re-exports it.
"""
from __future__ import annotations

import numpy as np


class PerEpisode:
  """An image field of a source batch: compact rows [M, ...] and, per episode, the row of each of
  its leading slots. `x[b]` is episode b padded to `item_shape` with `fill` (what `np.stack` of the
  padded episodes would hold at b, without the memory); slices and `np.asarray(x)` stack."""

  def __init__(self, rows: np.ndarray, index: list, item_shape: tuple, fill=0):
    self.rows, self.index, self.item_shape, self.fill = rows, index, tuple(item_shape), fill
    self.dtype = rows.dtype

  @property
  def shape(self):
    return (len(self.index),) + self.item_shape

  def __len__(self):
    return len(self.index)

  def __getitem__(self, b):
    if isinstance(b, slice):
      return np.stack([self[i] for i in range(len(self))[b]]) if len(range(len(self))[b]) else \
          np.zeros((0,) + self.item_shape, self.dtype)
    out = np.full(self.item_shape, self.fill, self.dtype)
    idx = self.index[b]
    if len(idx):
      out[:len(idx)] = self.rows[np.asarray(idx)]
    return out

  def __array__(self, dtype=None, copy=None):
    out = self[:]
    return out if dtype is None else out.astype(dtype)
