"""vimajax.data.shard_file reads what zarr reads from the shards store.write_shard writes, refuses a
layout it does not know (the reader then reads through zarr) and names a corrupt index."""

import numpy as np
import pytest
import zarr

from vimajax.data import pack, reader, schema, shard_file, store
from vimajax.data.synthetic import SyntheticSource

TASKS = ("visual_manipulation", "rotate", "follow_order")


def _shard(tmp_path, store_rgb=True):
  cfg = schema.DataConfig(store_rgb=store_rgb)
  reqs = [schema.EpisodeRequest(t, "train", a, 0) for a in range(2) for t in TASKS]
  raw = SyntheticSource(cfg, len(reqs)).generate(reqs)
  arrays = pack.pack_shard([(raw, b, r, 0) for b, r in enumerate(reqs)], cfg)
  if store_rgb:
    arrays["asset_rgb"][...] = 0  # a field without a file
    arrays["rgb"][1, int(arrays["num_steps"][1]) + 2, 0, 3, 4, 2] = 7  # a stored padding chunk
  store.write_shard(tmp_path, 0, arrays)
  return tmp_path / store.shard_name(0), arrays


@pytest.mark.parametrize("store_rgb", [False, True])
def test_direct_reads_equal_zarrs(tmp_path, store_rgb):
  root, arrays = _shard(tmp_path, store_rgb)
  group = zarr.open_group(str(root), mode="r")
  kinds = set()
  for name, a in arrays.items():
    f = shard_file.open_field(root / name)
    kinds.add(type(f).__name__)
    if isinstance(f, shard_file.ShardedField):
      for r in range(a.shape[0]):
        got = f.read(r)
        assert got.dtype == a.dtype and got.shape == a.shape[1:], name
        np.testing.assert_array_equal(got, group[name][r], err_msg=f"{name}[{r}]")
        np.testing.assert_array_equal(got, a[r], err_msg=f"{name}[{r}]")
      with pytest.raises(IndexError, match="out of range"):
        f.read(a.shape[0])
    else:
      assert isinstance(f, shard_file.WholeField), name
      np.testing.assert_array_equal(f.read_all(), group[name][...], err_msg=name)
  assert kinds == {"ShardedField", "WholeField"}


def test_unknown_layouts_are_refused(tmp_path):
  group = zarr.open_group(str(tmp_path / "g"), mode="w", zarr_format=3)
  group.create_array("gzip", shape=(4, 8), dtype="u1", compressors=zarr.codecs.GzipCodec())
  group.create_array("chunks", shape=(4, 8), dtype="u1", chunks=(2, 8),
                     compressors=store._compressor(np.uint8))
  group.create_array("shards", shape=(4, 8, 64), dtype="u1", chunks=(1, 8, 64), shards=(2, 8, 64),
                     compressors=store._compressor(np.uint8))
  for name in ("gzip", "chunks", "shards"):
    assert shard_file.open_field(tmp_path / "g" / name) is None, name


def test_corrupt_index_is_named(tmp_path):
  root, _ = _shard(tmp_path)
  f = shard_file.open_field(root / "seg")
  data = bytearray(f.path.read_bytes())
  data[-10] ^= 0xFF
  f.path.write_bytes(bytes(data))
  with pytest.raises(shard_file.ShardFileError, match="seg.*index checksum mismatch"):
    shard_file.open_field(root / "seg").read(0)


def test_dataset_reads_the_same_through_zarr(tmp_path):
  from vimajax import gen
  out = tmp_path / "ds"
  gen.generate(out=out, tasks=",".join(TASKS), episodes_per_task=3, num_envs=4, source="synthetic",
               shard_size=4, progress=False)
  direct = reader.open_dataset(out)
  idx = np.arange(len(direct))[::-1]
  want = direct.read_batch(idx)
  eps = [direct.episode(int(i)) for i in idx]
  via_zarr = reader.open_dataset(out, direct=False)
  got = via_zarr.read_batch(idx)
  assert not any(via_zarr._direct.values()) and any(direct._direct.values())
  for k in want:
    np.testing.assert_array_equal(got[k], want[k], err_msg=k)
  for i, ep in zip(idx, eps):
    other = via_zarr.episode(int(i))
    assert other.keys() == ep.keys()
    for k in ep:
      np.testing.assert_array_equal(other[k], ep[k], err_msg=f"{k}[{i}]")


def test_small_fields_load_as_asked_for(tmp_path):
  from vimajax import gen
  out = tmp_path / "ds"
  gen.generate(out=out, tasks=",".join(TASKS), episodes_per_task=3, num_envs=4, source="synthetic",
               shard_size=4, progress=False)
  ds = reader.open_dataset(out, cache_shards=1)
  ref = reader.open_dataset(out, direct=False)
  a = ds.episode(5, fields=["obj_bbox"], trim=False, decode=False)
  assert set(ds._cache[1]) == {"task_id", "obj_bbox"}  # episode 5 = shard 1, row 1
  np.testing.assert_array_equal(a["obj_bbox"], ref.episode(5, trim=False)["obj_bbox"])
  for i in (5, 4, 0, 5):  # more fields of a cached shard, then another shard evicting it
    got, want = ds.episode(i), ref.episode(i)
    assert got.keys() == want.keys()
    for k in want:
      np.testing.assert_array_equal(got[k], want[k], err_msg=f"{k}[{i}]")
  np.testing.assert_array_equal(ds.column("num_steps"), ref.column("num_steps"))


def test_a_format_1_dataset_is_refused_with_what_to_do(tmp_path):
  import json
  from vimajax import gen
  out = tmp_path / "ds"
  gen.generate(out=out, tasks="rotate", episodes_per_task=1, num_envs=2, source="synthetic",
               progress=False)
  manifest = json.loads((out / store.MANIFEST).read_text())
  (out / store.MANIFEST).write_text(json.dumps({**manifest, "format_version": 1}))
  for run in (lambda: reader.open_dataset(out),
              lambda: gen.generate(out=out, tasks="rotate", episodes_per_task=1, num_envs=2,
                                   source="synthetic", progress=False)):
    with pytest.raises(store.DatasetError,
                       match="format_version 1 unsupported .*reads 2.*another --out"):
      run()


def test_dataset_pickles_without_its_handles(tmp_path):
  import copy
  import pickle
  from vimajax import gen
  out = tmp_path / "ds"
  gen.generate(out=out, tasks="rotate", episodes_per_task=2, num_envs=2, source="synthetic",
               progress=False)
  ds = reader.open_dataset(out)
  want = ds.episode(1)
  for other in (pickle.loads(pickle.dumps(ds)), copy.deepcopy(ds)):
    assert not other._cache and not other._direct
    got = other.episode(1)
    for k in want:
      np.testing.assert_array_equal(got[k], want[k], err_msg=k)
  ds.clear_caches()
  assert not ds._cache and not ds._direct


def test_verify_reads_directly_and_through_zarr_and_names_a_mismatch(tmp_path):
  import json
  from vimajax import gen
  out = tmp_path / "ds"
  gen.generate(out=out, tasks=",".join(TASKS), episodes_per_task=3, num_envs=4, source="synthetic",
               shard_size=4, progress=False)
  reader.open_dataset(out).verify()
  reader.open_dataset(out, direct=False).verify()
  manifest = json.loads((out / store.MANIFEST).read_text())
  manifest["shards"][1]["checksum"] = "0" * 64
  (out / store.MANIFEST).write_text(json.dumps(manifest))
  for direct in (True, False):
    with pytest.raises(store.DatasetError, match="shard-00001: checksum mismatch"):
      reader.open_dataset(out, direct=direct).verify()
