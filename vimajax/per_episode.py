"""`PerEpisode`: an image field of a simulator-source batch, padded per episode on access.

The source (`vimajax.sim_source`) keeps only the frames and assets each episode uses; this view
makes them look like the stacked, padded array the writer expects without holding it in memory.
Moved out of `vimajax.sim_source`, which re-exports it. `ChunkRows`: compact rows kept as the
chunks the renderer fetched them in (`vimajax.sim_render.WarpItems`), so no call copies them into
one array.
"""
from __future__ import annotations

import numpy as np


class ChunkRows:
  """Rows [M, *row_shape] held as the arrays they arrived in: row i is chunks[chunk[i]][local[i]].
  Indexing with an int gives that row (a view); with a list or array of ints, a new stacked array;
  `take(idx, out)` fills `out` with those rows; `np.asarray(x)` stacks them all."""

  def __init__(self, chunks: list, chunk, local, row_shape: tuple, dtype):
    self.chunks, self.row_shape, self.dtype = list(chunks), tuple(row_shape), np.dtype(dtype)
    self.chunk, self.local = np.asarray(chunk, np.int64), np.asarray(local, np.int64)
    if self.chunk.shape != self.local.shape or self.chunk.ndim != 1:
      raise ValueError(f"chunk {self.chunk.shape} and local {self.local.shape} must be 1-D, "
                       "of one length")
    for c in self.chunks:
      if c.dtype != self.dtype or tuple(c.shape[1:]) != self.row_shape:
        raise ValueError(f"chunk of {c.dtype} {c.shape[1:]} != rows of {self.dtype} "
                         f"{self.row_shape}")
    if len(self.chunk) and (self.chunk.min() < 0 or self.chunk.max() >= len(self.chunks)):
      raise ValueError(f"chunk numbers must lie in [0, {len(self.chunks)})")
    sizes = np.asarray([len(c) for c in self.chunks], np.int64)
    if len(self.chunk) and (self.local.min() < 0 or (self.local >= sizes[self.chunk]).any()):
      raise ValueError("a local row lies outside its chunk")

  @property
  def shape(self):
    return (len(self.chunk),) + self.row_shape

  def __len__(self):
    return len(self.chunk)

  def __getitem__(self, i):
    if isinstance(i, (int, np.integer)):
      if not -len(self) <= i < len(self):
        raise IndexError(f"row {i} out of range for {len(self)} rows")
      return self.chunks[self.chunk[i]][self.local[i]]
    idx = np.arange(len(self))[i] if isinstance(i, slice) else np.asarray(i, np.int64)
    out = np.empty((len(idx),) + self.row_shape, self.dtype)
    self.take(idx, out)
    return out

  def take(self, idx, out: np.ndarray) -> None:
    """out[k] = row idx[k] for every k (rows of one chunk in one np.take)."""
    idx = np.asarray(idx, np.int64)
    if len(idx) and (idx.min() < -len(self) or idx.max() >= len(self)):
      raise IndexError(f"rows {idx.tolist()} out of range for {len(self)} rows")
    c, j = self.chunk[idx], self.local[idx]  # local rows are in range: checked at construction
    if len(c) and (c == c[0]).all():  # the usual case: one episode's rows, all of one chunk
      np.take(self.chunks[c[0]], j, axis=0, out=out[:len(c)], mode="clip")
      return
    for n in np.unique(c):  # rows across a chunk boundary (rare)
      at = np.flatnonzero(c == n)
      out[at] = np.take(self.chunks[n], j[at], axis=0)

  def __array__(self, dtype=None, copy=None):
    out = self[:]
    return out if dtype is None else out.astype(dtype)


def take_rows(rows, idx, out: np.ndarray) -> None:
  """out[:] = rows[idx] for an array or ChunkRows, without a temporary where rows is an array."""
  if isinstance(rows, ChunkRows):
    rows.take(idx, out)
  else:
    np.take(rows, idx, axis=0, out=out, mode="clip")  # callers check the range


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
