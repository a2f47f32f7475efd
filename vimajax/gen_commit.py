"""The shard writer of `vimajax.gen`: `_Committer` packs and writes shards on a pool of threads
while generation goes on, and records them in the manifest in shard order. With procs > 0 the
threads pack into shared memory and worker processes write (`vimajax.write_procs`)."""
from __future__ import annotations

import collections
import concurrent.futures
import os
import threading
import time
import traceback

from vimajax import write_procs
from vimajax.data import pack, schema, store
from vimajax.gen_spec import GenError


def check_write_procs(procs) -> int:
  """procs if it is a valid number of write processes (0: the writer threads write), or GenError."""
  top = os.cpu_count() or 1
  if isinstance(procs, bool) or not isinstance(procs, int) or not 0 <= procs <= top:
    raise GenError(f"--write-procs (write_procs) must be an integer in 0..{top} (0: the writer "
                   f"threads write the shards; N: N worker processes, at most the {top} cores), "
                   f"got {procs!r}")
  return procs


def _pack_into(refs, cfg, block) -> None:
  """pack.pack_shard of refs into the views of `block` (a write_procs.SharedShard)."""
  views = block.arrays(len(refs))
  try:
    if pack.pack_shard(refs, cfg, out=views) is not views:
      raise RuntimeError("pack_shard did not fill the shared-memory views")
  except BaseException as e:
    # the failed frames' views of the block would keep it from being unmapped on close
    traceback.clear_frames(e.__traceback__)
    raise


def default_writers() -> int:
  """Writer threads when none are asked for: one per core but one, 1..16."""
  return max(1, min(16, (os.cpu_count() or 2) - 1))


def check_shared_room(cfg, n: int, workers: int) -> None:
  """GenError unless `workers` shared blocks of n episodes each (--write-procs) fit in /dev/shm."""
  need = workers * write_procs.field_layout(schema.field_specs(cfg), n)[1]
  free = write_procs.free_shared_bytes()
  if free is not None and need > free:
    raise GenError(f"--write-procs needs {need / 2**30:.2f} GiB of shared memory ({workers} "
                   f"writer threads x a block of {n} episodes) but {write_procs._SHM_DIR} has "
                   f"{free / 2**30:.2f} GiB free; use a smaller --shard-size, fewer writer "
                   "threads, or --write-procs 0")


class _Committer:
  """Packs and writes shards on a pool of threads (overlapping generation) and records them in the
  manifest strictly in shard order: a shard written but not yet recorded when the run dies is
  debris, removed on resume (store.clean_debris)."""

  def __init__(self, root, manifest, cfg, workers=None, window=0, procs=0):
    self.root, self.manifest, self.cfg = root, manifest, cfg
    self.procs = check_write_procs(procs)
    self.workers = workers or default_writers()
    # shards that may be pending when `submit` returns: `window` (the shards of one source call),
    # at least 2 x workers - 1, so that one call's shards are written while the next call runs.
    # With only 2 x workers (30 shards of 32 at 15 writers) the generator waited for nearly all of
    # a 16,384-episode call's writing before it could start the next one (session 22, H200, RGB
    # stored: 40.4 of 130.7 s). Shards are recorded in order, so once the next call's shards are
    # submitted the earlier call's are all written: at most two calls' batches are alive, as before
    # (`_run` holds the last batch while the next call runs).
    self.keep = max(2 * self.workers - 1, window)
    self.pool = concurrent.futures.ThreadPoolExecutor(self.workers, thread_name_prefix="commit")
    self.pending = collections.deque()
    self.buffers = threading.local()  # per writer thread: its last shard's arrays (or shared block)
    self.busy_s = 0.0  # summed writer-thread time packing + writing (in a process: until done)
    self.pack_s = 0.0  # of which packing
    self.store_s = 0.0  # summed time in store.write_shard (on the threads or in the processes)
    self.wait_s = 0.0  # time the generator waited for the writers
    # procs > 0: each thread's block of shared memory holds `capacity` episodes, the first shard's
    # (shards come in order: only the run's last shard is shorter)
    self.capacity, self.blocks, self.blocks_lock = None, [], threading.Lock()
    self.writer_procs = write_procs.WriterProcs(procs) if procs else None

  def _write(self, s, refs):
    """Pack and write shard s -> (manifest entry, seconds in all, packing, in store.write_shard)."""
    t0 = time.perf_counter()
    if self.writer_procs is None:
      # each thread refills its last shard's arrays: no fresh ~4 MB per episode to page-fault
      arrays = pack.pack_shard(refs, self.cfg, out=getattr(self.buffers, "arrays", None))
      self.buffers.arrays = arrays
      t1 = time.perf_counter()
      entry = store.write_shard(self.root, s, arrays)
      stored = time.perf_counter() - t1
    else:
      block = self._block(len(refs))
      _pack_into(refs, self.cfg, block)
      t1 = time.perf_counter()
      entry, stored = self.writer_procs.write(self.root, s, block, len(refs))
    t2 = time.perf_counter()
    return entry, t2 - t0, t1 - t0, stored

  def _block(self, n):
    """This thread's block of shared memory, for at least n episodes."""
    block = getattr(self.buffers, "block", None)
    if block is None or block.capacity < n:
      new = write_procs.SharedShard(schema.field_specs(self.cfg), max(n, self.capacity or 0))
      with self.blocks_lock:
        self.blocks.append(new)
        if block is not None:
          self.blocks.remove(block)
          block.release()
      block = self.buffers.block = new
    return block

  def _check_room(self, n):
    """Before the first shard with procs > 0: every writer thread's block fits in shared memory."""
    check_shared_room(self.cfg, n, self.workers)

  def _record(self, fut, counts, state):
    entry, busy, *split = fut.result()  # re-raises a writer error
    self.busy_s += busy
    if split:
      self.pack_s += split[0]
      self.store_s += split[1]
    entry["counts"], entry["state"] = counts, state
    m = self.manifest
    m["shards"].append(entry)
    m["counts"] = {t: v["kept"] for t, v in state.items()}
    m["failed"] = {t: v["failed"] for t, v in state.items()}
    m["num_episodes"] = sum(m["counts"].values())

  def _record_ready(self, keep):
    """Record the finished shards at the head of the queue, waiting for the oldest while more than
    `keep` are pending, then rewrite the manifest once for all of them (its rewrite grows with the
    shard count: ~30 ms at 340 shards of 13 tasks, dev CPU)."""
    recorded = 0
    try:
      while self.pending and (len(self.pending) > keep or self.pending[0][0].done()):
        self._record(*self.pending.popleft())
        recorded += 1
    finally:
      if recorded:
        store.write_json_atomic(self.root / store.MANIFEST, self.manifest)

  def submit(self, s, refs, counts, state):
    if self.capacity is None:
      if self.writer_procs is not None:
        self._check_room(len(refs))
      self.capacity = len(refs)
    t0 = time.perf_counter()
    self._record_ready(keep=self.keep)  # bounds memory: see __init__
    self.wait_s += time.perf_counter() - t0
    self.pending.append((self.pool.submit(self._write, s, refs), counts, state))

  def close(self):
    t0 = time.perf_counter()
    try:
      while self.pending:
        self._record_ready(keep=len(self.pending) - 1)
    finally:
      for fut, _, _ in self.pending:
        fut.cancel()
      self.pool.shutdown(wait=True)
      if self.writer_procs is not None:  # after the threads: no write is in flight
        self.writer_procs.shutdown()
      for block in self.blocks:  # (they stay listed, released)
        block.release()
      self.wait_s += time.perf_counter() - t0
