"""Shared by tests/test_data.py and tests/test_write_procs.py: run `python -m vimajax.gen` and
kill it with SIGKILL once its first shard is committed to the manifest."""
import json
import signal
import subprocess
import time


def committed_shards(out) -> int:
  """Shards in the manifest of dataset dir `out` (0 while it is missing or half-written)."""
  try:
    return len(json.loads((out / "manifest.json").read_text())["shards"])
  except (FileNotFoundError, json.JSONDecodeError, KeyError):
    return 0


def kill_after_first_shard(cli, out, cwd, env, before_kill=None, timeout=240.0):
  """Starts `cli`, polls `out`'s manifest and sends SIGKILL once a shard is in it (first calling
  before_kill(pid), if given, for what must be seen while the process lives). Waits for the exit,
  asserts it was the kill, and returns before_kill's result."""
  proc = subprocess.Popen(cli, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
  deadline, seen = time.time() + timeout, None
  try:
    while time.time() < deadline and proc.poll() is None:
      if committed_shards(out) >= 1:
        seen = before_kill(proc.pid) if before_kill else None
        proc.send_signal(signal.SIGKILL)
        break
      time.sleep(0.02)
    proc.wait(timeout=60)
  finally:  # no orphan when the shard never came (or the wait timed out)
    if proc.poll() is None:
      proc.kill()
      proc.wait()
  assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode()[-2000:]
  return seen
