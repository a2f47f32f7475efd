"""Dataset store, reader, generation driver and object crops (synthetic episode source; no simulator)."""
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gen_kill import kill_after_first_shard
from vimajax import gen
from vimajax.data import inspect as dinspect
from vimajax.data import objects, open_dataset, pack, prompt_pieces, reader, schema, store
from vimajax.data.synthetic import SyntheticSource

ROOT = Path(__file__).resolve().parents[1]
PER_TASK = 2


def _gen(out, **kw):
  args = dict(episodes_per_task=PER_TASK, source="synthetic", num_envs=8, shard_size=8,
              progress=False, log=lambda *_: None)
  args.update(kw)
  return gen.generate(out, **args)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
  out = tmp_path_factory.mktemp("ds") / "vima-small"
  summary = _gen(out)
  return out, summary


# ----------------------------------------------------------------------------- round trip


def test_round_trip_shapes_dtypes_and_content(small):
  out, summary = small
  ds = open_dataset(out)
  assert len(ds) == PER_TASK * len(schema.TRAIN_TASKS) == summary["num_episodes"]
  assert ds.counts == {t: PER_TASK for t in schema.TRAIN_TASKS}
  specs = schema.field_specs(ds.cfg)
  src = SyntheticSource(ds.cfg, 1)
  seen = set()
  for i in range(len(ds)):
    padded = ds.episode(i, trim=False)
    ep = ds[i]
    n = int(ep["num_steps"])
    counts = {"frame": n + 1, "step": n, "asset": int(ep["num_assets"]), "piece": int(ep["num_pieces"])}
    for name, spec in specs.items():
      assert padded[name].shape == spec.shape and padded[name].dtype == np.dtype(spec.dtype), name
      want = spec.shape if spec.axis == "static" else (counts[spec.axis],) + spec.shape[1:]
      assert ep[name].shape == want and ep[name].dtype == np.dtype(spec.dtype), name
    task = ep["task"]
    assert task == schema.TASK_NAMES[int(ep["task_id"])] and bool(ep["success"])
    seen.add((task, int(ep["attempt"])))
    # the stored episode is exactly the source's episode for (task, partition, attempt, seed), packed
    req = schema.EpisodeRequest(task, "train", int(ep["attempt"]), 0)
    raw = src.generate([req])
    assert ep["prompt"] == raw["prompt"][0]
    ref = pack.pack_episode(raw, 0, req, int(ep["success_index"]), ds.cfg)
    for name in specs:
      np.testing.assert_array_equal(padded[name], ref[name], err_msg=name)
    # derived fields agree with their definitions
    np.testing.assert_array_equal(
        ep["action_bins"], schema.discretize_actions({k: ep[k] for k in schema.ACTION_KEYS}))
    pieces = prompt_pieces(padded)
    names = [schema.PLACEHOLDER_NAMES[a] for a in ep["asset_name"]]
    rebuilt = "".join(p if isinstance(p, str) else "{" + names[p] + "}" for p in pieces)
    assert rebuilt == ep["prompt"]
  assert len(seen) == len(ds)  # no duplicated episode
  for t in schema.TRAIN_TASKS:  # success_index runs 0..N-1 per task in attempt order
    idx = ds.task_index[t]
    k = [int(ds.episode(i, fields=["success_index"])["success_index"]) for i in idx]
    att = [int(ds.episode(i, fields=["attempt"])["attempt"]) for i in idx]
    assert k == list(range(PER_TASK)) and att == sorted(att)


def test_failed_attempts_counted_and_discarded(small):
  out, _ = small
  ds = open_dataset(out)
  src = SyntheticSource(ds.cfg, 1)
  for t in schema.TRAIN_TASKS:  # replay the attempt stream independently
    ok, a, kept = [], 0, []
    while len(kept) < PER_TASK:
      succ = bool(src.generate([schema.EpisodeRequest(t, "train", a, 0)])["success"][0])
      ok.append(succ)
      if succ:
        kept.append(a)
      a += 1
    assert ds.manifest["failed"][t] == ok.count(False)
    stored = sorted(int(ds.episode(i, fields=["attempt"])["attempt"]) for i in ds.task_index[t])
    assert stored == kept
  assert sum(ds.manifest["failed"].values()) > 0  # the synthetic source fails ~20%: path exercised


def test_reader_iteration_index_and_grain(small):
  out, _ = small
  ds = open_dataset(out)
  def keys(**kw):
    return [int(e["attempt"]) * 100 + int(e["task_id"])
            for e in ds.iter_episodes(fields=["attempt", "task_id"], **kw)]
  a, b, c = keys(shuffle=True, seed=3), keys(shuffle=True, seed=3), keys()
  assert a == b and a != c and sorted(a) == sorted(c) and len(set(c)) == len(ds)
  rot = list(ds.iter_episodes(tasks=["rotate"], fields=["task_id"]))
  assert len(rot) == PER_TASK and all(e["task"] == "rotate" for e in rot)
  with pytest.raises(KeyError, match="rotate"):
    ds.indices(["novel_adj_and_noun"])
  with pytest.raises(KeyError, match="valid"):
    ds.episode(0, fields=["nope"])
  with pytest.raises(IndexError):
    ds[len(ds)]
  steps = [int(ds.episode(i, fields=["num_steps"])["num_steps"]) for i in range(len(ds))]
  np.testing.assert_array_equal(ds.column("num_steps"), steps)
  idx = np.array([5, 0, len(ds) - 1, 9])
  batch = ds.read_batch(idx, fields=["obj_crop", "action_bins", "num_steps"])
  for j, i in enumerate(idx):
    ep = ds.episode(int(i), trim=False)
    for k, v in batch.items():
      np.testing.assert_array_equal(v[j], ep[k], err_msg=k)
  gs = pickle.loads(pickle.dumps(reader.GrainSource(out, fields=["obj_crop", "num_steps"])))
  import grain
  mds = grain.MapDataset.source(gs)
  assert len(mds) == len(ds) and mds[1]["obj_crop"].shape == schema.field_specs()["obj_crop"].shape
  np.testing.assert_array_equal(mds[1]["obj_crop"], ds.episode(1, trim=False)["obj_crop"])
  ds.verify()


def test_inspect_writes_stats_and_png(small, capsys):
  out, _ = small
  assert dinspect.main([str(out), "--episodes", "3"]) == 0
  stats = json.loads(capsys.readouterr().out.split("contact sheet:")[0])
  assert stats["episodes"] == len(open_dataset(out))
  assert stats["per_task"]["rotate"]["episodes"] == PER_TASK
  from PIL import Image
  img = Image.open(out / "contact_sheet.png")
  assert img.height > 3 * 128 // 2 and img.width > 256


def test_no_rgb_storage_keeps_crops(small, tmp_path):
  out, _ = small
  bare = tmp_path / "no-rgb"
  _gen(bare, tasks="rotate", store_rgb=False)
  ds, full = open_dataset(bare), open_dataset(out)
  assert "rgb" not in ds.fields and "rgb" not in ds[0] and "obj_crop" in ds[0]
  i_full = int(full.task_index["rotate"][0])
  for k in ("obj_crop", "obj_bbox", "asset_rgb", "seg", "action_bins"):
    np.testing.assert_array_equal(ds[0][k], full[i_full][k], err_msg=k)
  assert dinspect.main([str(bare), "--episodes", "1", "--png", str(tmp_path / "s.png")]) == 0
  assert (tmp_path / "s.png").stat().st_size > 1000


# ----------------------------------------------------------------------------- determinism / args


def test_determinism_independent_of_batch_size(small, tmp_path):
  out, _ = small
  other = tmp_path / "again"
  _gen(other, num_envs=3)  # different batching, same arguments otherwise
  m1, m2 = store.read_manifest(out), store.read_manifest(other)
  assert [s["checksum"] for s in m1["shards"]] == [s["checksum"] for s in m2["shards"]]
  assert m1["failed"] == m2["failed"]
  a, b = open_dataset(out), open_dataset(other)
  for i in (0, 7, len(a) - 1):
    ea, eb = a.episode(i, trim=False), b.episode(i, trim=False)
    for k in schema.field_specs(a.cfg):
      np.testing.assert_array_equal(ea[k], eb[k], err_msg=k)
  seeded = tmp_path / "seed1"
  _gen(seeded, seed=1, tasks="rotate")
  assert not np.array_equal(open_dataset(seeded)[0]["pose0_position"], a[2]["pose0_position"])


def test_bad_task_name_lists_valid_names(tmp_path, capsys):
  with pytest.raises(gen.GenError) as e:
    _gen(tmp_path / "x", tasks="rotate,not_a_task")
  for name in gen.valid_task_names():
    assert name in str(e.value)
  assert gen.main(["--tasks", "rotat", "--source", "synthetic", "--out", str(tmp_path / "y")]) == 2
  err = capsys.readouterr().err
  assert "rotat" in err and "visual_manipulation" in err and "pick_in_order_then_restore" in err
  with pytest.raises(gen.GenError, match="not in partition"):
    _gen(tmp_path / "z", tasks="same_texture")  # held out of train (L4)
  with pytest.raises(gen.GenError, match="valid: auto, jax, warp"):
    _gen(tmp_path / "z", backend="cuda")
  with pytest.raises(gen.GenError, match="L1, L2, L3, L4"):
    _gen(tmp_path / "z", partition="L5")
  assert gen.resolve_tasks("all", "L4") == list(schema.HELD_OUT_TASKS)
  assert not (tmp_path / "x").exists() and not (tmp_path / "z").exists()


def test_other_arguments_against_existing_dir_error(small):
  out, _ = small
  with pytest.raises(gen.GenError, match="episodes_per_task"):
    _gen(out, episodes_per_task=PER_TASK + 1)
  assert _gen(out)["num_episodes"] == PER_TASK * len(schema.TRAIN_TASKS)  # complete: a no-op


def test_runs_record_the_revision_and_a_resume_across_revisions_says_so(tmp_path):
  out, said = tmp_path / "rev", []
  run = lambda **kw: _gen(out, tasks="rotate,twist", episodes_per_task=4, num_envs=2,
                          shard_size=2, log=said.append, **kw)
  run(max_seconds=0)
  run(max_seconds=0)  # a resume by the same checkout: quiet
  manifest = store.read_manifest(out)
  assert not manifest["complete"] and len(manifest["runs"]) == 2
  assert manifest["runs"][0]["revision"] == manifest["runs"][1]["revision"]
  assert manifest["runs"][0]["revision"] == gen._revision()
  if (ROOT / ".git").exists():
    assert len(manifest["runs"][0]["revision"].split("+")[0]) == 40  # the commit's sha
  assert not any("begun by revision" in line for line in said), said
  manifest["runs"][0]["revision"] = "0123abc"  # as if begun by another checkout
  store.write_json_atomic(out / store.MANIFEST, manifest)
  run()
  assert any("begun by revision(s) 0123abc" in line for line in said), said
  assert store.read_manifest(out)["complete"]


# ----------------------------------------------------------------------------- resume after kill -9


def _cli(out, extra=()):
  return [sys.executable, "-m", "vimajax.gen", "--source", "synthetic", "--out", str(out),
          "--tasks", "rotate,rearrange,twist", "--episodes-per-task", "4", "--shard-size", "2",
          "--num-envs", "2", "--no-progress", *extra]


def test_resume_after_sigkill_equals_uninterrupted_run(tmp_path):
  env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
  killed = tmp_path / "killed"
  kill_after_first_shard(_cli(killed), killed, ROOT, env)
  manifest = store.read_manifest(killed)
  assert not manifest["complete"] and 1 <= len(manifest["shards"]) < 6
  with pytest.raises(store.DatasetError, match="incomplete"):
    open_dataset(killed)
  # debris of a kill between the shard rename and the manifest update, and of a half-written shard
  (killed / "shard-00005").mkdir(exist_ok=True)
  (killed / ".tmp-shard-00004").mkdir(exist_ok=True)
  done = subprocess.run(_cli(killed), cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
  assert done.returncode == 0, done.stderr[-2000:]
  assert "removed uncommitted" in done.stdout and "SYNTHETIC" in done.stdout
  ref = tmp_path / "ref"
  gen.generate(ref, tasks="rotate,rearrange,twist", episodes_per_task=4, shard_size=2, num_envs=5,
               source="synthetic", progress=False, log=lambda *_: None)
  mk, mr = store.read_manifest(killed), store.read_manifest(ref)
  assert mk["complete"] and [s["checksum"] for s in mk["shards"]] == [s["checksum"] for s in mr["shards"]]
  assert mk["counts"] == mr["counts"] == {"rotate": 4, "rearrange": 4, "twist": 4}
  assert mk["failed"] == mr["failed"]
  dk, dr = open_dataset(killed), open_dataset(ref)
  dk.verify()
  keys = [(e["task"], int(e["attempt"])) for e in dk.iter_episodes(fields=["attempt"])]
  assert keys == [(e["task"], int(e["attempt"])) for e in dr.iter_episodes(fields=["attempt"])]
  assert len(set(keys)) == 12
  assert sorted(p.name for p in killed.iterdir() if p.name.startswith("shard-")) == [
      f"shard-{i:05d}" for i in range(6)]
  summary = json.loads((killed / "summary.json").read_text())
  assert summary["synthetic"] and summary["num_episodes"] == 12


# ----------------------------------------------------------------------------- object views


def _scene():
  seg = np.zeros((128, 256), np.uint8)
  rgb = np.zeros((128, 256, 3), np.uint8)
  seg[10:14, 20:30] = 5  # 4 rows x 10 cols -> h = 3, w = 9
  rgb[10:14, 20:30] = (200, 10, 10)
  seg[50, 100] = 6  # a single pixel: not visible
  seg[60:124, 30:94] = 7  # 64 x 64
  rgb[60:124, 30:94] = np.arange(64, dtype=np.uint8)[None, :, None] * 3
  return rgb, seg


def test_object_view_boxes_order_and_padding():
  rgb, seg = _scene()
  v = objects.object_view(rgb, seg, np.array([6, 5, 9, 7]), num_slots=6)
  np.testing.assert_array_equal(v["mask"], [True, True, False, False, False, False])
  np.testing.assert_array_equal(v["index"], [1, 3, -1, -1, -1, -1])  # visible first, in id order
  np.testing.assert_array_equal(v["bbox"][0], [(20 + 29) // 2, (10 + 13) // 2, 3, 9])
  np.testing.assert_array_equal(v["bbox"][1], [(30 + 93) // 2, (60 + 123) // 2, 63, 63])
  assert not v["bbox"][2:].any() and not v["crop"][2:].any()
  # the 4 x 10 crop is padded to 10 x 10 (3 rows before, 3 after) and enlarged 10 -> 32
  sq = objects.pad_to_square(rgb[10:14, 20:30])
  assert sq.shape == (10, 10, 3) and not sq[:3].any() and not sq[7:].any()
  assert (sq[3:7] == (200, 10, 10)).all()
  crop = v["crop"][0]
  assert crop.shape == (32, 32, 3) and (crop[16, :, 0] == 200).all()
  assert not crop[0].any() and not crop[-1].any()
  # 64 -> 32 area resize of a horizontal ramp: each output column is the mean of two source columns
  ramp = np.rint(np.arange(0, 64, 2) * 3 + 1.5)
  np.testing.assert_array_equal(v["crop"][1][:, :, 0], np.tile(ramp, (32, 1)))


def test_resize_area_matches_brute_force_supersampling():
  rng = np.random.default_rng(0)
  img = rng.integers(0, 256, (48, 48, 3)).astype(np.uint8)  # scale 1.5
  sup = np.repeat(np.repeat(img.astype(np.float64), 2, 0), 2, 1)  # 96 x 96, then 3 x 3 blocks
  want = np.rint(sup.reshape(32, 3, 32, 3, 3).mean(axis=(1, 3)))
  got = objects.resize_area(img, 32).astype(np.float64)
  assert np.abs(got - want).max() <= 1 and (got == want).mean() > 0.99
  small = rng.integers(0, 256, (16, 16, 3)).astype(np.uint8)  # integer enlargement = replication
  np.testing.assert_array_equal(objects.resize_area(small, 32), np.repeat(np.repeat(small, 2, 0), 2, 1))
  flat = np.full((7, 7, 3), 77, np.uint8)  # a constant image stays constant at any scale
  assert (objects.resize_area(flat, 32) == 77).all()
  with pytest.raises(ValueError, match="square"):
    objects.resize_area(img[:10], 32)


def test_discretize_actions_rule():
  acts = {"pose0_position": np.array([[0.25, -0.5], [0.75, 0.5], [0.5, 0.0]], np.float32),
          "pose0_rotation": np.array([[-1, 0, 0.5, 1]] * 3, np.float32),
          "pose1_position": np.array([[0.9, -0.9]] * 3, np.float32),  # out of range: clipped
          "pose1_rotation": np.zeros((3, 4), np.float32)}
  bins = schema.discretize_actions(acts)
  np.testing.assert_array_equal(bins[:, 0], [0, 49, 25])  # ceil(0.5 * 49) = 25
  np.testing.assert_array_equal(bins[:, 1], [0, 99, 50])  # ceil(0.5 * 99) = 50
  np.testing.assert_array_equal(bins[0, 2:6], [0, 25, 37, 49])  # u = 0, .5, .75, 1
  np.testing.assert_array_equal(bins[0, 6:8], [49, 0])
  dec = schema.undiscretize_bins(bins)
  assert np.abs(dec["pose0_position"] - acts["pose0_position"]).max() <= 0.0201
  try:  # cross-check with the policy side once it exists
    from models import action as model_action
    to_bins = model_action.action_to_bins
  except Exception:  # noqa: BLE001
    return
  rng = np.random.default_rng(0)
  rand = {k: rng.uniform(-1.2, 1.2, (500, schema.ACTION_DIMS[k])).astype(np.float32) for k in acts}
  for a in (acts, rand):
    np.testing.assert_array_equal(np.asarray(to_bins(a)), schema.discretize_actions(a))


def test_object_view_jax_matches_numpy_bit_for_bit():
  import jax
  rgb, seg = _scene()
  src = SyntheticSource(schema.DataConfig(), 2)
  raw = src.generate([schema.EpisodeRequest("rearrange", "train", a, 0) for a in range(2)])
  frames_rgb = np.concatenate([raw["rgb"][:, :2].reshape((-1, 128, 256, 3)), rgb[None]])
  frames_seg = np.concatenate([raw["seg"][:, :2].reshape((-1, 128, 256)), seg[None]])
  ids = np.array([3, 4, 5, 6, 7, 8, 9, 10])  # slot ids of the synthetic scenes; 5, 6, 7 in _scene
  got = jax.jit(lambda r, s: objects.object_views_jax(r, s, ids, 9))(frames_rgb, frames_seg)
  want = objects.object_views(frames_rgb, frames_seg, ids, 9)
  for k in want:
    np.testing.assert_array_equal(np.asarray(got[k]), want[k], err_msg=k)
  one = jax.jit(lambda r, s: objects.object_view_jax(r, s, np.array([3])))
  rng = np.random.default_rng(1)
  for _ in range(12):  # rectangles from 1 px to full image: enlarging and shrinking paths
    img = rng.integers(0, 256, (128, 256, 3), dtype=np.uint8)
    sg = np.zeros((128, 256), np.uint8)
    hh, ww = rng.integers(1, 129), rng.integers(1, 257)
    y, x = rng.integers(0, 129 - hh), rng.integers(0, 257 - ww)
    sg[y:y + hh, x:x + ww] = 3
    a, b = one(img, sg), objects.object_view(img, sg, np.array([3]))
    for k in b:
      np.testing.assert_array_equal(np.asarray(a[k]), b[k], err_msg=f"{k} {hh}x{ww}")


def test_vocabularies_agree_with_the_task_registry():
  tasks = pytest.importorskip("vimajax.tasks")
  prompts = pytest.importorskip("vimajax.tasks.prompts")
  assert tuple(tasks.ALL_TASKS) == schema.TASK_NAMES
  assert tuple(prompts.PLACEHOLDER_NAMES) == schema.PLACEHOLDER_NAMES
  assert (prompts.NONE, prompts.OBJECT, prompts.SCENE) == (
      schema.ASSET_NONE, schema.ASSET_OBJECT, schema.ASSET_SCENE)
  assert tuple(tasks.LEVELS) == tuple(schema.PARTITION_LEVELS[p] for p in schema.PARTITIONS)
  for p in schema.PARTITIONS:  # same task sets per partition
    assert set(tasks.PARTITIONS[schema.PARTITION_LEVELS[p]]) == set(schema.PARTITION_TASKS[p]), p
