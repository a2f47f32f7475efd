"""Direct reads of the arrays of a dataset shard (`vimajax.data.store`), without zarr's read path.

The file is zarr's own (sharding codec, index at the end, crc32c over the index); this reads the
index once, then only the chunks of the requested episode: one `os.pread` and one Blosc decode into
the output per stored chunk, the fill value for the rest; a small field (one chunk) is one read and
one decode. zarr's `getitem` reads the index again and runs its async codec pipeline per call: on
the dev CPU an episode of `obj_crop` took 2.45 ms through zarr and 0.66 ms here, of `rgb` 5.98 vs
0.85 ms, and a shard's 38 small fields ~53 ms (synthetic dataset). `open_field` returns None for a
layout it does not know (another codec chain, several chunks, ...), and the reader then reads
through zarr. tests/test_shard_file.py checks every field against zarr's reads.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import google_crc32c
import numcodecs
import numpy as np

_EMPTY = np.iinfo(np.uint64).max
_BLOSC = numcodecs.Blosc()  # Blosc frames describe themselves: any instance decodes any frame


class ShardFileError(RuntimeError):
  """A shard file does not match its zarr metadata (corrupt or truncated)."""


def _little_bytes(codecs: list) -> bool:
  return all(c.get("configuration", {}).get("endian", "little") == "little"
             for c in codecs if c["name"] == "bytes")


def _layout(meta: dict):
  """(shape, dtype, inner chunk shape or None, fill) when `meta` is a layout of vimajax.data.store:
  one chunk of bytes little-endian + blosc (inner None), or one shard of such chunks with a bytes +
  crc32c index at the end, chunked per episode or per (episode, slot); else None."""
  try:
    if meta["zarr_format"] != 3 or meta["node_type"] != "array" or meta.get("storage_transformers"):
      return None
    shape = tuple(meta["shape"])
    grid = meta["chunk_grid"]
    if grid["name"] != "regular" or tuple(grid["configuration"]["chunk_shape"]) != shape:
      return None  # one chunk (or shard) per array only
    key = meta["chunk_key_encoding"]
    if key["name"] != "default" or key.get("configuration", {}).get("separator", "/") != "/":
      return None
    dtype = np.dtype(meta["data_type"]).newbyteorder("<")
    fill = np.asarray(meta["fill_value"], dtype)
    codecs = meta["codecs"]
    if [c["name"] for c in codecs] == ["bytes", "blosc"] and _little_bytes(codecs):
      return shape, dtype, None, fill
    (codec,) = codecs
    cfg = codec["configuration"]
    if codec["name"] != "sharding_indexed" or cfg.get("index_location", "end") != "end":
      return None
    inner = [c["name"] for c in cfg["codecs"]]
    index = [c["name"] for c in cfg["index_codecs"]]
    if inner != ["bytes", "blosc"] or index != ["bytes", "crc32c"]:
      return None
    if not _little_bytes(cfg["codecs"] + cfg["index_codecs"]):
      return None
    chunk = tuple(cfg["chunk_shape"])
    lead = next((k for k in range(1, len(shape)) if chunk[k] == shape[k]), len(shape))
    if (len(chunk) != len(shape) or set(chunk[:lead]) != {1} or chunk[lead:] != shape[lead:]
        or lead > 2):
      return None  # chunks of one episode or one (episode, slot), full in the trailing axes
  except (KeyError, TypeError, ValueError):
    return None
  return shape, dtype, chunk, fill


def open_field(array_dir: str | Path) -> "ShardedField | WholeField | None":
  """The direct reader of a stored array (None: a layout this module does not read)."""
  array_dir = Path(array_dir)
  layout = _layout(json.loads((array_dir / "zarr.json").read_bytes()))
  if layout is None:
    return None
  shape, dtype, chunk, fill = layout
  path = array_dir / "c" / "/".join(["0"] * len(shape))
  if chunk is None:
    return WholeField(path, shape, dtype, fill)
  return ShardedField(path, shape, dtype, chunk, fill)


class WholeField:
  """A small field stored as one chunk: `read_all()` -> the whole array."""

  def __init__(self, path: Path, shape: tuple, dtype: np.dtype, fill: np.ndarray):
    self.path, self.shape, self.dtype, self.fill = path, shape, dtype, fill

  def read_all(self) -> np.ndarray:
    out = np.empty(self.shape, self.dtype)
    try:
      data = self.path.read_bytes()
    except FileNotFoundError:
      out[...] = self.fill
      return out
    _BLOSC.decode(data, out=out.reshape(-1).view(np.uint8))
    return out


class ShardedField:
  """One sharded array of a shard directory: `read(r)` -> episode r as a new array."""

  def __init__(self, path: Path, shape: tuple, dtype: np.dtype, chunk: tuple, fill: np.ndarray):
    self.path, self.shape, self.dtype, self.fill = path, shape, dtype, fill
    self.grid = tuple(s // c for s, c in zip(shape, chunk))
    self.slots = int(np.prod(self.grid[1:], dtype=np.int64))  # chunks per episode
    self._index = None

  def index(self) -> np.ndarray | None:
    """[episodes, slots, 2] (offset, length) of every chunk; None: no file (all fill)."""
    if self._index is None:
      n = int(np.prod(self.grid, dtype=np.int64))
      size = n * 16 + 4
      try:
        with open(self.path, "rb") as f:
          f.seek(0, os.SEEK_END)
          if f.tell() < size:
            raise ShardFileError(f"{self.path}: {f.tell()} bytes, shorter than its index ({size})")
          f.seek(-size, os.SEEK_END)
          tail = f.read(size)
      except FileNotFoundError:
        self._index = False
        return None
      raw, crc = tail[:-4], int(np.frombuffer(tail[-4:], "<u4")[0])
      if google_crc32c.value(raw) != crc:
        raise ShardFileError(f"{self.path}: shard index checksum mismatch")
      self._index = np.frombuffer(raw, "<u8").reshape(self.grid[0], self.slots, 2)
    return self._index if self._index is not False else None

  def read(self, r: int, out: np.ndarray | None = None) -> np.ndarray:
    """Episode r, into `out` when given (C-contiguous, of the episode's shape and dtype)."""
    if not 0 <= r < self.shape[0]:
      raise IndexError(f"episode {r} out of range [0, {self.shape[0]})")
    if out is None:
      out = np.empty(self.shape[1:], self.dtype)
    elif out.shape != self.shape[1:] or out.dtype != self.dtype or not out.flags.c_contiguous:
      raise ValueError(f"out must be C-contiguous {self.dtype} {self.shape[1:]}, got {out.dtype} "
                       f"{out.shape}")
    rows = out.reshape(self.slots, -1)
    index = self.index()
    if index is None:
      rows[...] = self.fill
      return out
    fd = None
    try:
      for j, (offset, length) in enumerate(index[r]):
        if offset == _EMPTY:
          rows[j] = self.fill
          continue
        if fd is None:
          fd = os.open(self.path, os.O_RDONLY)
        data = os.pread(fd, int(length), int(offset))
        if len(data) != length:
          raise ShardFileError(f"{self.path}: chunk ({r}, {j}) truncated")
        _BLOSC.decode(data, out=rows[j].view(np.uint8))
    finally:
      if fd is not None:
        os.close(fd)
    return out
