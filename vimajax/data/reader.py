"""Reading a demonstration dataset: random access by episode, an iterator, a grain data source.

  ds = open_dataset("data/vima-small")
  len(ds); ep = ds[i]                     # dict of numpy arrays, trimmed to the episode's length
  ds.episode(i, fields=("obj_crop", "action_bins"), trim=False)   # padded, only some fields
  for ep in ds.iter_episodes(shuffle=True, seed=0, tasks=["rotate"]): ...
  ds.task_index["rotate"]                 # global indices of that task's episodes
  GrainSource("data/vima-small")          # grain RandomAccessDataSource (padded, picklable)

Global episode i lives in shard i // shard_size at row i % shard_size; its task is
tasks[i % n_tasks] (the slot plan of vimajax.gen), which the reader checks against the stored
task_id. Small fields of a shard are decoded once and cached (LRU of shards); image-sized fields
are read one episode at a time straight from their shard files (`vimajax.data.shard_file`: the
cached shard index, then only that episode's stored chunks), through zarr for a layout it does not
know.
"""
from __future__ import annotations

import asyncio
import collections
import os
import threading
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np
import zarr
from zarr.core.sync import sync

from vimajax.data import schema, store
from vimajax.data.shard_file import ShardedField, WholeField, open_field

_COUNTS = ("num_steps", "num_assets", "num_pieces")
_TRIM = {"frame": lambda n: n["num_steps"] + 1, "step": lambda n: n["num_steps"],
         "asset": lambda n: n["num_assets"], "piece": lambda n: n["num_pieces"]}


def _await_all(reads) -> list:
  """Runs zarr's async reads (coroutines) concurrently on zarr's event loop; results in order."""
  async def run():
    return await asyncio.gather(*reads)
  return sync(run())


def _gather(arrays, index):
  return _await_all([a._async_array.getitem(index) for a in arrays])


class Dataset:
  """A demonstration dataset directory written by vimajax.gen (see module docstring)."""

  def __init__(self, root: str | Path, cache_shards: int = 8, allow_incomplete: bool = False,
               direct: bool = True):
    """direct: read the shard files directly (`vimajax.data.shard_file`) where their layout is
    store's; False: every read goes through zarr (the same arrays, slower)."""
    self.root = Path(root)
    self.direct = direct
    self.manifest = store.read_manifest(self.root)
    if not self.manifest["complete"] and not allow_incomplete:
      raise store.DatasetError(f"{self.root} is incomplete (generation interrupted?); rerun the same "
                               "vimajax.gen command to finish it, or pass allow_incomplete=True")
    ident = self.manifest["identity"]
    self.cfg = schema.DataConfig(**self.manifest["config"])
    self.fields = schema.field_specs(self.cfg)
    self.tasks: list[str] = list(ident["tasks"])
    self.shard_size: int = ident["shard_size"]
    self.shards = [s["name"] for s in self.manifest["shards"]]
    self._len = sum(s["num_episodes"] for s in self.manifest["shards"])
    self.task_of = np.array([self.tasks[i % len(self.tasks)] for i in range(self._len)], dtype=object)
    self.task_index = {t: np.flatnonzero(self.task_of == t) for t in self.tasks}
    self.counts = {t: len(v) for t, v in self.task_index.items()}
    self._small = [k for k, s in self.fields.items() if _episode_bytes(s) < store._BIG_FIELD_BYTES]
    self._small_set = set(self._small)
    self._cache_shards = cache_shards
    self._reset()

  def _reset(self):
    """Fresh handles and caches (in a new process after a fork: grain workers); `_pid` is set last,
    so a thread of the child that sees it also sees the child's own lock."""
    self._lock = threading.Lock()
    self._groups: dict[int, zarr.Group] = {}
    self._cache: collections.OrderedDict[int, dict] = collections.OrderedDict()
    self._direct: collections.OrderedDict[tuple, ShardedField | WholeField | None] = (
        collections.OrderedDict())
    self._pid = os.getpid()

  def clear_caches(self) -> None:
    """Forget every cached shard (small fields, shard indexes, zarr handles)."""
    with self._lock:
      self._reset()

  def __getstate__(self):  # picklable (multiprocessing, deepcopy): without handles, caches, lock
    skip = ("_lock", "_groups", "_cache", "_direct", "_pid")
    return {k: v for k, v in self.__dict__.items() if k not in skip}

  def __setstate__(self, state):
    self.__dict__.update(state)
    self._reset()

  def __len__(self) -> int:
    return self._len

  def __getitem__(self, i: int) -> dict:
    return self.episode(i)

  def __repr__(self) -> str:
    return f"Dataset({str(self.root)!r}, episodes={self._len}, tasks={len(self.tasks)})"

  def _group(self, s: int) -> zarr.Group:
    if os.getpid() != self._pid:
      self._reset()
    if s not in self._groups:
      self._groups[s] = zarr.open_group(str(self.root / self.shards[s]), mode="r")
    return self._groups[s]

  def _field(self, s: int, field: str) -> ShardedField | WholeField | None:
    """The direct reader of a field of shard s (None: read it through zarr). Bounded like the
    small-field cache: a sharded one holds its shard index (~9 KB)."""
    if os.getpid() != self._pid:
      self._reset()
    k = (s, field)
    with self._lock:  # grain's reader threads share this Dataset
      if k in self._direct:
        self._direct.move_to_end(k)
        return self._direct[k]
    got = open_field(self.root / self.shards[s] / field) if self.direct else None
    with self._lock:
      self._direct[k] = got
      while len(self._direct) > 8 * self._cache_shards * len(self.fields):
        self._direct.popitem(last=False)
    return got

  def _read_big(self, s: int, rows, fields, out: dict | None = None, pos=None) -> dict:
    """Image-sized fields of shard s at `rows`: direct reads where the layout is store's, else all
    of a field's rows requested from zarr concurrently. Returns {field: [arrays]}, or with `out`
    fills out[field][pos[k]] with row k (no temporaries for the direct reads) and returns {}."""
    got, via_zarr = {}, []
    for f in fields:
      direct = self._field(s, f)
      if not isinstance(direct, ShardedField):
        via_zarr.append(f)
      elif out is None:
        got[f] = [direct.read(int(r)) for r in rows]
      else:
        for p, r in zip(pos, rows):
          direct.read(int(r), out=out[f][p])
    if via_zarr:
      g = self._group(s)
      values = iter(_await_all([g[f]._async_array.getitem(int(r)) for f in via_zarr for r in rows]))
      for f in via_zarr:
        if out is None:
          got[f] = [next(values) for _ in rows]
        else:
          for p in pos:
            out[f][p] = next(values)
    return got

  def _small_fields(self, s: int, fields: Iterable[str] | None = None) -> dict:
    """The small fields of shard s (all of them, or at least `fields`), decoded whole and cached
    per shard (LRU of `cache_shards`); a shard's fields are loaded as they are first asked for."""
    if os.getpid() != self._pid:
      self._reset()
    want = self._small if fields is None else [k for k in fields if k in self._small_set]
    with self._lock:
      have = self._cache.get(s)
      if have is not None:
        self._cache.move_to_end(s)
        if all(k in have for k in want):
          return have
    have = dict(have or {})
    values = {}
    for k in want:
      if k in have:
        continue
      direct = self._field(s, k)
      if isinstance(direct, WholeField):
        values[k] = direct.read_all()
    rest = [k for k in want if k not in have and k not in values]
    if rest:
      g = self._group(s)
      values.update(zip(rest, _gather([g[k] for k in rest], slice(None))))
    have.update(values)
    with self._lock:
      self._cache[s] = have
      self._cache.move_to_end(s)
      while len(self._cache) > self._cache_shards:
        self._cache.popitem(last=False)
    return have

  def episode(self, i: int, fields: Sequence[str] | None = None, trim: bool = True,
              decode: bool = True) -> dict:
    """Episode i as a dict of numpy arrays with the schema's per-episode shapes.

    fields: subset to read (default all). trim: cut frame/step/asset/piece axes to the episode's
    counts. decode: also add 'task' (str) and 'prompt' (str).
    """
    i = int(i)
    if not 0 <= i < self._len:
      raise IndexError(f"episode {i} out of range [0, {self._len})")
    fields = list(self.fields) if fields is None else list(fields)
    unknown = [f for f in fields if f not in self.fields]
    if unknown:
      raise KeyError(f"unknown fields {unknown}; valid: {', '.join(self.fields)}")
    s, r = divmod(i, self.shard_size)
    need = ["task_id"] + fields + list(_COUNTS) * trim + ["prompt_bytes", "prompt_len"] * decode
    small = self._small_fields(s, need)
    if int(small["task_id"][r]) != schema.TASK_NAMES.index(self.task_of[i]):
      raise store.DatasetError(f"episode {i}: stored task_id does not match the slot plan")
    big = [f for f in fields if f not in self._small_set]
    got = self._read_big(s, [r], big)
    out = {f: small[f][r] if f in self._small_set else got[f][0] for f in fields}
    if trim:
      counts = {k: int(small[k][r]) for k in _COUNTS}
      for f in fields:
        axis = self.fields[f].axis
        if axis in _TRIM:
          out[f] = out[f][:_TRIM[axis](counts)]
    if decode:
      out["task"] = self.task_of[i]
      out["prompt"] = decode_prompt(small["prompt_bytes"][r], small["prompt_len"][r])
    return out

  def read_batch(self, indices: Sequence[int], fields: Sequence[str] | None = None) -> dict:
    """Padded episodes stacked into a batch: {field: [len(indices), ...]} (no trimming).

    Small fields come from the per-shard cache and image-sized ones are read directly from their
    shard files (`vimajax.data.shard_file`), so a batch costs less than len(indices) episode()
    calls.
    """
    idx = np.asarray(indices, np.int64).reshape(-1)
    if idx.size and (idx.min() < 0 or idx.max() >= self._len):
      raise IndexError(f"indices outside [0, {self._len})")
    fields = list(self.fields) if fields is None else list(fields)
    unknown = [f for f in fields if f not in self.fields]
    if unknown:
      raise KeyError(f"unknown fields {unknown}; valid: {', '.join(self.fields)}")
    shard, row = np.divmod(idx, self.shard_size)
    out = {f: np.empty((idx.size,) + self.fields[f].shape, self.fields[f].dtype) for f in fields}
    for s in np.unique(shard):
      pos = np.flatnonzero(shard == s)
      rows = row[pos]
      small = self._small_fields(int(s), ["task_id"] + fields)
      if (small["task_id"][rows] != [schema.TASK_NAMES.index(t) for t in self.task_of[idx[pos]]]).any():
        raise store.DatasetError(f"shard {s}: stored task_id does not match the slot plan")
      for f in fields:
        if f in self._small_set:
          out[f][pos] = small[f][rows]
      big = [f for f in fields if f not in self._small_set]
      self._read_big(int(s), rows, big, out=out, pos=pos)
    return out

  def iter_episodes(self, shuffle: bool = False, seed: int = 0, tasks: Iterable[str] | None = None,
                    fields: Sequence[str] | None = None, trim: bool = True) -> Iterator[dict]:
    """Every episode once (of `tasks` if given), in index order or a seeded permutation."""
    idx = self.indices(tasks)
    if shuffle:
      idx = np.random.default_rng(seed).permutation(idx)
    for i in idx:
      yield self.episode(int(i), fields=fields, trim=trim)

  def indices(self, tasks: Iterable[str] | None = None) -> np.ndarray:
    if tasks is None:
      return np.arange(self._len)
    tasks = list(tasks)
    bad = [t for t in tasks if t not in self.task_index]
    if bad:
      raise KeyError(f"tasks {bad} not in this dataset; it holds: {', '.join(self.tasks)}")
    return np.sort(np.concatenate([self.task_index[t] for t in tasks]))

  def column(self, field: str) -> np.ndarray:
    """A small field for every episode, e.g. column('num_steps') for length bucketing."""
    if field not in self._small:
      raise KeyError(f"column() reads small fields only: {', '.join(self._small)}")
    return np.concatenate([self._small_fields(s, [field])[field] for s in range(len(self.shards))])

  def verify(self) -> None:
    """Recompute every shard's content checksum against the manifest (raises on mismatch)."""
    for s, entry in enumerate(self.manifest["shards"]):
      n = entry["num_episodes"]
      arrays = {}
      for k in self.fields:
        f = self._field(s, k)
        if isinstance(f, WholeField):
          arrays[k] = f.read_all()
        elif isinstance(f, ShardedField):
          arrays[k] = np.empty((n,) + self.fields[k].shape, self.fields[k].dtype)
          for r in range(n):
            f.read(r, out=arrays[k][r])
      rest = [k for k in self.fields if k not in arrays]
      if rest:
        g = self._group(s)
        arrays.update(zip(rest, _gather([g[k] for k in rest], slice(None))))
      arrays = {k: arrays[k] for k in self.fields}
      if store.content_checksum(arrays) != entry["checksum"]:
        raise store.DatasetError(f"{entry['name']}: checksum mismatch")


def _episode_bytes(spec: schema.FieldSpec) -> int:
  return int(np.prod(spec.shape, dtype=np.int64)) * np.dtype(spec.dtype).itemsize


def open_dataset(root: str | Path, **kw) -> Dataset:
  return Dataset(root, **kw)


def decode_prompt(prompt_bytes: np.ndarray, prompt_len) -> str:
  return bytes(np.asarray(prompt_bytes[:int(prompt_len)], np.uint8)).decode("utf-8")


def prompt_pieces(ep: dict) -> list[str | int]:
  """The multimodal prompt of an episode: text pieces (str) and asset slots (int), in order."""
  data = bytes(np.asarray(ep["prompt_bytes"][:int(ep["prompt_len"])], np.uint8))
  out = []
  for kind, a, b, slot in zip(ep["piece_kind"][:int(ep["num_pieces"])], ep["piece_start"],
                              ep["piece_end"], ep["piece_asset"]):
    out.append(int(slot) if kind == schema.PIECE_IMAGE else data[a:b].decode("utf-8"))
  return out


class GrainSource:
  """grain RandomAccessDataSource over a dataset: padded episodes (fixed shapes), picklable.

  Only the path and field list travel to grain workers; each process opens its own zarr handles.
  """

  def __init__(self, root: str | Path, fields: Sequence[str] | None = None, trim: bool = False):
    self._root, self._fields, self._trim = str(root), fields, trim
    self._ds = Dataset(root)

  def __len__(self) -> int:
    return len(self._ds)

  def __getitem__(self, record_key: int) -> dict:
    return self._ds.episode(int(record_key), fields=self._fields, trim=self._trim, decode=False)

  def __repr__(self) -> str:
    return f"GrainSource(root={self._root!r}, fields={self._fields!r}, trim={self._trim})"

  def __getstate__(self):
    return {"root": self._root, "fields": self._fields, "trim": self._trim}

  def __setstate__(self, state):
    self.__init__(state["root"], state["fields"], state["trim"])
