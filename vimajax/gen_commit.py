"""The shard writer of `vimajax.gen`: `_Committer` packs and writes shards on a pool of threads
while generation goes on, and records them in the manifest in shard order."""
from __future__ import annotations

import collections
import concurrent.futures
import threading
import time

from vimajax.data import pack, store


class _Committer:
  """Packs and writes shards on a pool of threads (overlapping generation) and records them in the
  manifest strictly in shard order: a shard written but not yet recorded when the run dies is
  debris, removed on resume (store.clean_debris)."""

  def __init__(self, root, manifest, cfg, workers=None, window=0):
    import os
    self.root, self.manifest, self.cfg = root, manifest, cfg
    self.workers = workers or max(1, min(16, (os.cpu_count() or 2) - 1))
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
    self.buffers = threading.local()  # per writer thread: the arrays of its last shard
    self.busy_s = 0.0  # summed worker time packing + writing
    self.wait_s = 0.0  # time the generator waited for the writers

  def _write(self, s, refs):
    t0 = time.perf_counter()
    # each thread refills its last shard's arrays: no fresh ~4 MB per episode to page-fault
    arrays = pack.pack_shard(refs, self.cfg, out=getattr(self.buffers, "arrays", None))
    self.buffers.arrays = arrays
    entry = store.write_shard(self.root, s, arrays)
    return entry, time.perf_counter() - t0

  def _record(self, fut, counts, state):
    entry, busy = fut.result()  # re-raises a writer error
    self.busy_s += busy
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
      self.wait_s += time.perf_counter() - t0
