"""Writing shards in worker processes (`python -m vimajax.gen --write-procs N`; vimajax.gen_commit).

A writer thread packs its shard into its own block of shared memory (`SharedShard`, reused shard
after shard) and hands the block to one of N spawned processes (`WriterProcs`), which runs
`store.write_shard` (Blosc encoding, sha256, the file writes: most of a shard's writing time, and
serialised by the GIL on threads) on numpy views of it. Only small messages cross the pipe: the
block's name, per field (name, shape, dtype, byte offset), the dataset root and the shard index.

The workers never import jax. They start without the parent's __main__ (spawn would rerun it:
`python -m vimajax.gen` imports jax), and before anything of vimajax is unpickled the pool
initializer (`_BOOT`, run by builtins.exec) registers the packages vimajax and vimajax.data without
running their __init__ (both import jax, through vimajax.layout and vimajax.data.objects) and
vimajax.layout as the one constant vimajax.data.schema takes from it, so that `vimajax.data.store`
loads with numpy, zarr and the real `vimajax.data.schema`. A worker ignores SIGINT (Ctrl-C lets the
generator record the shards in flight, as with threads) and exits when the parent dies (kill -9:
no orphans holding the shared memory, which multiprocessing's resource tracker then unlinks).
"""
from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import multiprocessing
import os
import sys
import threading
import time
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

from vimajax.data import store

_ALIGN = 64  # bytes; each field's region starts on a cache line
_SHM_DIR = "/dev/shm"  # where POSIX shared memory lives on Linux (a tmpfs)
_MAX_ATTACHED = 64  # blocks a worker keeps mapped (one per writer thread; outgrown ones drop out)


def field_layout(specs: dict, capacity: int) -> tuple[tuple, int]:
  """Per field (name, per-episode shape, dtype str, byte offset) in a block holding `capacity`
  episodes of every field of `specs` (schema.field_specs), and the block's size in bytes."""
  fields, offset = [], 0
  for name, spec in specs.items():
    dtype = np.dtype(spec.dtype)
    fields.append((name, tuple(spec.shape), dtype.str, offset))
    nbytes = capacity * int(np.prod(spec.shape, dtype=np.int64)) * dtype.itemsize
    offset += -(-nbytes // _ALIGN) * _ALIGN
  return tuple(fields), offset


def free_shared_bytes() -> int | None:
  """Free bytes of the tmpfs behind shared memory (None: not Linux's /dev/shm). Pages of a block
  are taken when first written, and a full tmpfs kills the writer with SIGBUS, so the committer
  checks the room up front."""
  if not os.path.isdir(_SHM_DIR):
    return None
  st = os.statvfs(_SHM_DIR)
  return st.f_bavail * st.f_frsize


def _views(buf, fields) -> dict[str, np.ndarray]:
  return {k: np.ndarray(shape, np.dtype(dtype), buffer=buf, offset=offset)
          for k, shape, dtype, offset in fields}


class SharedShard:
  """One writer thread's shard buffers: every field of `specs` for up to `capacity` episodes in one
  block of shared memory, episode-major per field (the first n episodes are a C-contiguous view)."""

  def __init__(self, specs: dict, capacity: int):
    self.capacity = capacity
    self.fields, size = field_layout(specs, capacity)
    self.shm = shared_memory.SharedMemory(create=True, size=max(size, 1))

  def message(self, n: int) -> tuple[str, tuple]:
    """What a worker needs for the first n episodes: (block name, ((field, shape, dtype, byte
    offset), ...))."""
    if not 1 <= n <= self.capacity:
      raise ValueError(f"{n} episodes do not fit a block of {self.capacity}")
    return self.shm.name, tuple((k, (n,) + shape, dtype, off)
                                for k, shape, dtype, off in self.fields)

  def arrays(self, n: int) -> dict[str, np.ndarray]:
    """Views of the first n episodes, per field [n, *shape] (pack.pack_shard's `out`)."""
    return _views(self.shm.buf, self.message(n)[1])

  def release(self) -> None:
    """Unmap and unlink the block (a view still alive keeps its mapping until it goes)."""
    with contextlib.suppress(BufferError):
      self.shm.close()
    with contextlib.suppress(FileNotFoundError):
      self.shm.unlink()


# ----------------------------------------------------------------------------- the worker side

_attached: collections.OrderedDict = collections.OrderedDict()  # block name -> SharedMemory


def _attach(name: str) -> shared_memory.SharedMemory:
  shm = _attached.pop(name, None)
  if shm is None:
    shm = shared_memory.SharedMemory(name=name)
  _attached[name] = shm
  while len(_attached) > _MAX_ATTACHED:
    with contextlib.suppress(BufferError):
      _attached.popitem(last=False)[1].close()
  return shm


def write_shared(root: str, index: int, name: str, fields: tuple) -> tuple[dict, float]:
  """In a worker: store.write_shard of the arrays `fields` of block `name` -> (the shard's manifest
  entry, seconds spent)."""
  t0 = time.perf_counter()
  entry = store.write_shard(Path(root), index, _views(_attach(name).buf, fields))
  return entry, time.perf_counter() - t0


def worker_started() -> int:
  """In a worker: nothing (importing this module loads store); its pid."""
  return os.getpid()


_BOOT = """
import multiprocessing, os, signal, sys, threading, types
signal.signal(signal.SIGINT, signal.SIG_IGN)
for name, path in packages:
    module = types.ModuleType(name)
    module.__path__ = [path]
    sys.modules.setdefault(name, module)
layout = types.ModuleType("vimajax.layout")
layout.MAX_OBJECTS = max_objects
sys.modules.setdefault("vimajax.layout", layout)
parent = multiprocessing.parent_process()
threading.Thread(target=lambda: (parent.join(), os._exit(1)), daemon=True).start()
"""


def _boot_names() -> dict:
  import vimajax
  import vimajax.data
  from vimajax.layout import MAX_OBJECTS
  packages = [(m.__name__, os.path.dirname(m.__file__)) for m in (vimajax, vimajax.data)]
  return {"packages": packages, "max_objects": MAX_OBJECTS}


# ----------------------------------------------------------------------------- the parent side

_MAIN_LOCK = threading.Lock()


@contextlib.contextmanager
def _main_hidden():
  """While a worker is spawned: __main__ without __spec__ and __file__, so that the worker does not
  rerun it (multiprocessing.spawn.get_preparation_data reads them)."""
  main = sys.modules["__main__"]
  with _MAIN_LOCK:
    saved = {k: main.__dict__[k] for k in ("__spec__", "__file__") if k in main.__dict__}
    main.__spec__ = None
    main.__dict__.pop("__file__", None)
    try:
      yield
    finally:
      main.__dict__.pop("__spec__", None)
      main.__dict__.update(saved)


class _Pool(concurrent.futures.ProcessPoolExecutor):
  """A spawn pool whose workers start without the parent's __main__ (workers are spawned on
  demand by submit, from whichever thread submits)."""

  def _spawn_process(self):
    with _main_hidden():
      super()._spawn_process()


class WriterProcs:
  """`procs` spawned worker processes writing shards from shared memory (never fork: the parent
  runs JAX and CUDA threads). They start at once, in the background."""

  def __init__(self, procs: int):
    self.procs = procs
    self.pool = _Pool(procs, mp_context=multiprocessing.get_context("spawn"), initializer=exec,
                      initargs=(_BOOT, _boot_names()))
    self.started = [self.pool.submit(worker_started) for _ in range(procs)]

  def write(self, root: Path, index: int, block: SharedShard, n: int) -> tuple[dict, float]:
    """Shard `index` from the first n episodes of `block` -> (manifest entry, worker seconds).
    Blocks the calling writer thread (which must not touch the block meanwhile); re-raises the
    worker's error."""
    name, fields = block.message(n)
    return self.pool.submit(write_shared, os.path.abspath(root), index, name, fields).result()

  def shutdown(self) -> None:
    self.pool.shutdown(wait=True, cancel_futures=True)
