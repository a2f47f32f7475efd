"""Fast checks (no simulator) of what the GPU benchmarks rely on: gen's time budget leaves a
resumable dataset that completes into the same shards as an uninterrupted run, with several writer
threads committing in order; the source_obj hook; the benchmark profile keys; the oracle table's
acceptance marks and the task grouping; PerEpisode padding."""
import numpy as np
import pytest

from benchmarks import oracles
from vimajax import gen
from vimajax.data import open_dataset, schema, store
from vimajax.data.synthetic import SyntheticSource
from vimajax.sim_source import PerEpisode

TASKS = "rotate,rearrange,twist"


def _gen(out, **kw):
  args = dict(tasks=TASKS, episodes_per_task=6, source="synthetic", num_envs=4, shard_size=2,
              progress=False, log=lambda *_: None)
  args.update(kw)
  return gen.generate(out, **args)


def test_budget_stop_resumes_to_the_same_dataset(tmp_path):
  ref = _gen(tmp_path / "ref")
  assert ref["complete"] and ref["this_run"]["committed_episodes"] == 18
  prof = ref["this_run"]["profile"]
  assert {"source_s", "write_busy_s", "write_wait_s", "writers"} <= set(prof)
  # one source call of 12 envs (stopped by the budget), then the rest at another batch size
  part = _gen(tmp_path / "cut", max_seconds=0.0, writers=3, num_envs=12)
  assert part["this_run"]["attempts"] <= 12
  assert not part["complete"] and 0 < part["num_episodes"] < 18
  assert store.read_manifest(tmp_path / "cut")["complete"] is False
  assert part["this_run"]["profile"]["writers"] == 3
  done = _gen(tmp_path / "cut", writers=3)
  assert done["complete"] and done["num_episodes"] == 18
  m1, m2 = store.read_manifest(tmp_path / "ref"), store.read_manifest(tmp_path / "cut")
  assert [s["checksum"] for s in m1["shards"]] == [s["checksum"] for s in m2["shards"]]
  assert [s["name"] for s in m2["shards"]] == [store.shard_name(i) for i in range(9)]
  a, b = open_dataset(tmp_path / "ref"), open_dataset(tmp_path / "cut")
  for i in (0, 9, 17):
    np.testing.assert_array_equal(a[i]["seg"], b[i]["seg"])


def test_source_obj_is_used_and_checked(tmp_path):
  src = SyntheticSource(schema.DataConfig(), 4)
  s = _gen(tmp_path / "a", source_obj=src, tasks="rotate", episodes_per_task=2)
  assert s["source"] == src.name and s["num_episodes"] == 2
  with pytest.raises(gen.GenError, match="num_envs"):
    _gen(tmp_path / "b", source_obj=SyntheticSource(schema.DataConfig(), 2))


def test_per_episode_pads_and_stacks():
  rows = np.arange(3 * 2, dtype=np.int16).reshape(3, 2)
  pe = PerEpisode(rows, [[2, 0], [], [1]], (4, 2), fill=-1)
  assert pe.shape == (3, 4, 2) and len(pe) == 3
  np.testing.assert_array_equal(pe[0], [[4, 5], [0, 1], [-1, -1], [-1, -1]])
  assert (pe[1] == -1).all()
  np.testing.assert_array_equal(np.asarray(pe)[2, 0], [2, 3])
  np.testing.assert_array_equal(pe[1:], np.asarray(pe)[1:])


def _cell(level, success, episodes, steps, lo, hi):
  return dict(level=level, episodes=episodes, success=success, failure=episodes - success,
              truncated=0, resampled=1, steps_mean=steps, steps_min=lo, steps_max=hi,
              steps_mean_success=steps, steps_hist={}, objects_mean=3.0, objects_min=3,
              objects_max=3, shapes={0: 3, 1: 1}, textures={5: 4})


def test_oracle_table_marks_and_groups():
  cells = {"rotate": _cell("train", 1000, 1000, 1.0, 1, 1),
           "rearrange": _cell("train", 985, 1000, 2.6, 1, 4),  # 98.5 % and +30 % steps
           "same_texture": _cell("L4", 999, 1000, 2.0, 2, 2)}
  meta = dict(executor="physics", backend="warp", device="test", seeds=1000, num_envs=8,
              groups=[dict(level="train", episodes=2000, wall_s=1.0, sample_s=0.1,
                           first_batch_s=0.5, batches=2)])
  md = oracles.markdown(cells, meta)
  rows = {line.split(" | ")[1]: line for line in md.splitlines() if line.startswith("| 0") or
          line.startswith("| 1")}
  assert set(rows) == {"rotate", "rearrange", "same_texture"}
  assert "| yes | yes |" in rows["rotate"] and "| NO | NO |" in rows["rearrange"]
  assert "99.9% (999/1000)" in rows["same_texture"] and "| yes | yes |" in rows["same_texture"]
  assert list(rows) == ["rotate", "rearrange", "same_texture"]  # paper order
  assert oracles.groups(["same_texture", "rotate"]) == [("train", ["rotate"]), ("L4", ["same_texture"])]
  with pytest.raises(oracles.OracleBenchError, match="valid"):
    oracles.groups(["stack_blocks"])
