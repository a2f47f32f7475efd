"""Shards written by worker processes (`vimajax.gen --write-procs N`, `vimajax.write_procs`): the
same files as the writer threads write, no jax in the workers, a worker's error raised in the
generator, resume after kill -9, and the argument check (synthetic source; no simulator)."""
import json
import os
import sys
import time
from pathlib import Path

import pytest

from gen_kill import kill_after_first_shard
from vimajax import gen
from vimajax.data import schema
from vimajax.data.synthetic import SyntheticSource
from vimajax.gen_commit import _Committer

ROOT = Path(__file__).resolve().parents[1]
TASKS = "rotate,rearrange,twist"
# 15 episodes in shards of 2: 8 shards, the last of one episode (a shorter view of the blocks)
PER_TASK, SHARD = 5, 2
needs_proc = pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads /proc")


def _gen(out, **kw):
  args = dict(tasks=TASKS, episodes_per_task=PER_TASK, shard_size=SHARD, source="synthetic",
              num_envs=6, progress=False, log=lambda *_: None)
  args.update(kw)
  return gen.generate(out, **args)


@pytest.fixture(scope="module")
def threads_ref(tmp_path_factory):
  out = tmp_path_factory.mktemp("threads") / "ds"
  _gen(out, writers=2)
  return out


def _assert_same_dataset(got: Path, want: Path):
  """Every file byte for byte; the manifest (shard checksums included) and summary up to the
  run's own record (start time, wall time, profile, directory)."""
  def files(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.name not in ("manifest.json", "summary.json")}
  a, b = files(got), files(want)
  assert sorted(a) == sorted(b)
  assert [k for k in a if a[k] != b[k]] == []
  ma, mb = (json.loads((r / "manifest.json").read_text()) for r in (got, want))
  assert [s["checksum"] for s in ma["shards"]] == [s["checksum"] for s in mb["shards"]]
  ma.pop("runs"), mb.pop("runs")
  assert ma == mb
  sa, sb = (json.loads((r / "summary.json").read_text()) for r in (got, want))
  for s in (sa, sb):
    s.pop("out"), s.pop("this_run")
  assert sa == sb


def test_procs_write_the_files_the_threads_write(threads_ref, tmp_path):
  summary = _gen(tmp_path / "procs", writers=2, write_procs=2)
  prof = summary["this_run"]["profile"]
  assert prof["write_procs"] == 2 and prof["write_store_s"] > 0 and prof["write_pack_s"] > 0
  assert len(list(threads_ref.glob("shard-*"))) == 8
  _assert_same_dataset(tmp_path / "procs", threads_ref)


def _refs(cfg, n):
  reqs = [schema.EpisodeRequest("rotate", "train", a, 0) for a in range(n)]
  raw = SyntheticSource(cfg, n).generate(reqs)
  return [(raw, b, r, b) for b, r in enumerate(reqs)]


def _manifest():
  return {"shards": [], "counts": {}, "failed": {}, "num_episodes": 0}


def _submit(c, s, refs):
  c.submit(s, refs, {"rotate": len(refs)},
           {"rotate": {"kept": len(refs) * (s + 1), "next_attempt": 0, "failed": 0}})


def _maps(pid) -> str:
  return Path(f"/proc/{pid}/maps").read_text()


@needs_proc
def test_workers_load_store_without_jax_and_blocks_are_unlinked(tmp_path):
  import multiprocessing
  cfg = schema.DataConfig()
  refs = _refs(cfg, 2)
  sizes = (1, 2, 2)  # the one writer thread's block outgrows its first shard
  threads = _Committer(tmp_path / "threads", _manifest(), cfg, workers=1)
  c = _Committer(tmp_path / "procs", _manifest(), cfg, workers=1, procs=1)
  try:
    for s, n in enumerate(sizes):
      _submit(threads, s, refs[:n])
      _submit(c, s, refs[:n])
    c._record_ready(keep=0)  # all written
    maps = [_maps(p.pid) for p in multiprocessing.active_children()]
    assert len(maps) == 1
    assert "blosc" in maps[0] and "jaxlib" not in maps[0]  # numcodecs' Blosc, not jax
    assert "jaxlib" in _maps(os.getpid())  # (the parent has jax)
  finally:
    c.close()
    threads.close()
  assert c.manifest["shards"] == threads.manifest["shards"]  # names, sizes, checksums
  assert [s["num_episodes"] for s in c.manifest["shards"]] == list(sizes)
  assert len(c.blocks) == 1 and c.blocks[0].capacity == 2
  assert not [b for b in c.blocks if os.path.exists(f"/dev/shm/{b.shm.name}")]
  assert not multiprocessing.active_children()


def test_a_worker_error_is_raised_in_the_generator(tmp_path):
  cfg = schema.DataConfig()
  root = tmp_path / "a-file"  # write_shard cannot make its temp dir in it
  root.write_text("")
  c = _Committer(root, _manifest(), cfg, workers=2, procs=2)
  with pytest.raises(NotADirectoryError) as err:
    try:
      for s in range(3):
        _submit(c, s, _refs(cfg, 2))
    finally:
      c.close()  # as gen_loop._run: it records (re-raising) what is pending, then shuts down
  assert type(err.value.__cause__).__name__ == "_RemoteTraceback"  # raised in a process
  assert "write_shard" in str(err.value.__cause__)
  assert not c.manifest["shards"]
  assert not [b for b in c.blocks if os.path.exists(f"/dev/shm/{b.shm.name}")]


def _children(pid) -> list[int]:
  out = []
  for d in Path("/proc").iterdir():
    if d.name.isdigit():
      try:
        if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
          out.append(int(d.name))
      except (OSError, IndexError, ValueError):
        pass
  return out


def _alive(pid) -> bool:
  try:
    return (Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]) != "Z"
  except OSError:
    return False


@needs_proc
def test_resume_after_kill_9_with_write_procs_gives_the_same_dataset(threads_ref, tmp_path):
  killed = tmp_path / "killed"
  cli = [sys.executable, "-m", "vimajax.gen", "--source", "synthetic", "--out", str(killed),
         "--tasks", TASKS, "--episodes-per-task", str(PER_TASK), "--shard-size", str(SHARD),
         "--num-envs", "2", "--no-progress", "--write-procs", "2"]
  env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")

  def look(pid):  # the workers and the resource tracker, started from `python -m vimajax.gen` (jax imported)
    children = _children(pid)
    return children, [_maps(p) for p in children]

  children, maps = kill_after_first_shard(cli, killed, ROOT, env, before_kill=look)
  assert any("blosc" in m for m in maps) and not any("jaxlib" in m for m in maps)
  deadline = time.time() + 60
  while time.time() < deadline and any(map(_alive, children)):
    time.sleep(0.05)
  assert not [p for p in children if _alive(p)]  # no orphan workers
  (killed / ".tmp-shard-00007").mkdir(exist_ok=True)  # debris of a half-written shard
  _gen(killed, writers=2, write_procs=2)
  _assert_same_dataset(killed, threads_ref)


def test_too_little_shared_memory_is_an_error_before_any_shard(tmp_path, monkeypatch):
  from vimajax import write_procs
  monkeypatch.setattr(write_procs, "free_shared_bytes", lambda: 2**20)
  with pytest.raises(gen.GenError, match="GiB of shared memory .* --write-procs 0"):
    _gen(tmp_path / "x", writers=2, write_procs=1)
  assert not (tmp_path / "x" / "manifest.json").exists()  # refused before the dataset was begun
  assert not list((tmp_path / "x").glob("shard-*"))


@pytest.mark.parametrize("bad", ["-1", str((os.cpu_count() or 1) + 1)])
def test_bad_write_procs_is_an_error_naming_the_range(tmp_path, capsys, bad):
  out = tmp_path / "x"
  assert gen.main(["--source", "synthetic", "--out", str(out), "--write-procs", bad]) == 2
  err = capsys.readouterr().err
  assert f"in 0..{os.cpu_count()}" in err and f"got {bad}" in err
  assert not out.exists()
  with pytest.raises(gen.GenError, match="--write-procs"):
    _Committer(tmp_path, _manifest(), None, procs=1.5)
