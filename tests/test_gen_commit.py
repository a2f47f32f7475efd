"""The shard committer's window: one source call's shards are written while the next call runs."""
import threading
import time

from vimajax.gen_commit import _Committer


def _blocked_committer(tmp_path, window):
  manifest = {"shards": [], "counts": {}, "failed": {}, "num_episodes": 0}
  c = _Committer(tmp_path, manifest, cfg=None, workers=1, window=window)
  gate = threading.Event()

  def write(s, refs):
    gate.wait()
    return {"shard": s, "num_episodes": len(refs), "bytes": 0}, 0.0

  c._write = write  # pool.submit(self._write, ...) picks up the stand-in
  return c, gate, manifest


def _submit(c, s):
  c.submit(s, [None] * 2, {"a": 2}, {"a": {"kept": 2 * (s + 1), "failed": 0}})


def _pending_after_submits(c, n, seconds=1.0):
  """Submits shards 0..n-1 on a thread; how many returned before `seconds`."""
  done = []
  th = threading.Thread(target=lambda: [(_submit(c, s), done.append(s)) for s in range(n)])
  th.start()
  th.join(seconds)
  return len(done), th


def test_window_lets_a_call_worth_of_shards_pend_without_waiting(tmp_path):
  c, gate, manifest = _blocked_committer(tmp_path, window=5)
  # keep = max(2 x 1 - 1, 5) = 5: a submit waits only while more than 5 shards pend, so submits
  # 0..5 return and the 7th waits for the blocked writer
  returned, th = _pending_after_submits(c, 8)
  assert returned == 6, returned
  assert not manifest["shards"]  # nothing written yet
  gate.set()
  th.join(5)
  assert not th.is_alive()
  c.close()
  assert [e["shard"] for e in manifest["shards"]] == list(range(8))  # recorded in shard order
  assert manifest["num_episodes"] == 16


def test_without_window_the_generator_waits_after_two_per_writer(tmp_path):
  c, gate, manifest = _blocked_committer(tmp_path, window=0)
  returned, th = _pending_after_submits(c, 8)
  assert returned == 2, returned
  gate.set()
  th.join(5)
  c.close()
  assert [e["shard"] for e in manifest["shards"]] == list(range(8))
