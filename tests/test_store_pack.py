"""The batched writer path: pack.pack_shard equals np.stack of pack_episode, and write_shard writes
the files zarr itself writes (synthetic source; no simulator)."""

import numpy as np
import pytest
import zarr

from vimajax.data import pack, schema, store
from vimajax.data.synthetic import SyntheticSource
from vimajax.per_episode import ChunkRows
from vimajax.sim_source import PerEpisode

TASKS = ("visual_manipulation", "rotate", "rearrange", "follow_order", "sweep_without_exceeding")
VIEW_KEYS = ("obj_bbox", "obj_crop", "obj_mask", "obj_index",
             "asset_bbox", "asset_crop", "asset_obj_mask", "asset_obj_index")


def _batch(cfg, attempts, tasks=TASKS):
  reqs = [schema.EpisodeRequest(t, "train", a, 0) for a in attempts for t in tasks]
  return SyntheticSource(cfg, len(reqs)).generate(reqs), reqs


def _stacked(refs, cfg):
  eps = [pack.pack_episode(raw, b, req, k, cfg) for raw, b, req, k in refs]
  return {name: np.stack([e[name] for e in eps]) for name in eps[0]}


def _assert_same(got, want):
  assert list(got) == list(want)
  for name in want:
    assert got[name].dtype == want[name].dtype and got[name].shape == want[name].shape, name
    np.testing.assert_array_equal(got[name], want[name], err_msg=name)


def _as_chunks(rows, size=3):
  """rows as WarpItems returns them: the arrays of chunks of `size` rows, filed in reverse order."""
  pieces = [rows[s:s + size] for s in range(0, len(rows), size)][::-1]
  n = len(pieces)
  chunk = np.asarray([n - 1 - i // size for i in range(len(rows))])
  return ChunkRows(pieces, chunk, np.arange(len(rows)) % size, rows.shape[1:], rows.dtype)


def _with_device_views(raw, reqs, cfg, chunked=False):
  """The GPU source's form: view fields present, image and view fields as compact PerEpisode rows
  (chunked: those rows as ChunkRows)."""
  eps = [pack.pack_episode(raw, b, r, 0, cfg) for b, r in enumerate(reqs)]
  out = dict(raw)
  frames = [int(e["num_steps"]) + 1 for e in eps]
  assets = [int(e["num_assets"]) for e in eps]
  for name in VIEW_KEYS + ("rgb", "seg", "asset_rgb", "asset_seg"):
    full = np.stack([e[name] for e in eps]) if name in VIEW_KEYS or name in eps[0] else raw[name]
    counts = assets if name.startswith("asset_") else frames
    rows = np.concatenate([full[b, :c] for b, c in enumerate(counts)])
    starts = np.cumsum([0] + counts[:-1])
    index = [list(range(s, s + c)) for s, c in zip(starts, counts)]
    rows = _as_chunks(rows) if chunked else rows
    out[name] = PerEpisode(rows, index, full.shape[1:], -1 if name.endswith("index") else 0)
  return out


@pytest.mark.parametrize("store_rgb", [False, True])
def test_pack_shard_equals_stacked_pack_episode(store_rgb):
  cfg = schema.DataConfig(store_rgb=store_rgb)
  raw_a, reqs_a = _batch(cfg, range(2))
  raw_b, reqs_b = _batch(cfg, range(2, 4))
  # a shard mixing two source batches, episodes out of batch order, repeated success indices
  refs = [(raw_a, b, r, b // 2) for b, r in enumerate(reqs_a)]
  refs += [(raw_b, b, r, 7) for b, r in reversed(list(enumerate(reqs_b)))]
  steps = [int(raw["num_steps"][b]) for raw, b, _, _ in refs]
  assert min(steps) < cfg.t_max  # padded steps and frames are covered
  assert len({r.task for _, _, r, _ in refs}) == len(TASKS)
  want = _stacked(refs, cfg)
  _assert_same(pack.pack_shard(refs, cfg), want)
  # the GPU form of the same episodes gives the same arrays
  dev_a, dev_b = _with_device_views(raw_a, reqs_a, cfg), _with_device_views(raw_b, reqs_b, cfg)
  dev_refs = [({id(raw_a): dev_a, id(raw_b): dev_b}[id(raw)], b, r, k) for raw, b, r, k in refs]
  _assert_same(pack.pack_shard(dev_refs, cfg), want)
  _assert_same(_stacked(dev_refs, cfg), want)
  # and so does it with the rows held as the renderer's fetched chunks
  ch_a = _with_device_views(raw_a, reqs_a, cfg, chunked=True)
  ch_b = _with_device_views(raw_b, reqs_b, cfg, chunked=True)
  assert isinstance(ch_a["seg"].rows, ChunkRows) and len(ch_a["seg"].rows.chunks) > 1
  ch_refs = [({id(raw_a): ch_a, id(raw_b): ch_b}[id(raw)], b, r, k) for raw, b, r, k in refs]
  _assert_same(pack.pack_shard(ch_refs, cfg), want)


def test_pack_shard_overwrites_reused_arrays():
  cfg = schema.DataConfig(store_rgb=False)
  raw, reqs = _batch(cfg, range(2))
  dev = _with_device_views(raw, reqs, cfg)
  first = pack.pack_shard([(dev, b, r, 0) for b, r in enumerate(reqs)], cfg)
  for a in first.values():
    a[...] = 1  # stale contents everywhere, padding included
  refs = [(dev, b, r, 3) for b, r in reversed(list(enumerate(reqs)))]
  again = pack.pack_shard(refs, cfg, out=first)
  assert again["seg"] is first["seg"]
  _assert_same(again, _stacked(refs, cfg))
  smaller = pack.pack_shard(refs[:3], cfg, out=first)  # another size: fresh arrays
  assert smaller["seg"] is not first["seg"]
  _assert_same(smaller, _stacked(refs[:3], cfg))


def _bad(raw, **changes):
  out = dict(raw)
  for k, v in changes.items():
    if v is None:
      del out[k]
    else:
      out[k] = v
  return out


def test_pack_shard_raises_the_errors_of_pack_episode():
  cfg = schema.DataConfig(store_rgb=False)
  raw, reqs = _batch(cfg, range(1))
  long_prompt = ["x" * (cfg.max_prompt_bytes + 1)] + raw["prompt"][1:]
  names = raw["asset_name"].copy()
  names[0] = np.roll(names[0], 1)  # a -1 before a placeholder (or an unused asset)
  steps = raw["num_steps"].copy()
  cases = {
      "lacks": _bad(raw, ee=None),
      "num_steps=0 outside": _bad(raw, num_steps=steps * 0),
      f"num_steps={cfg.t_max + 1} outside": _bad(raw, num_steps=steps * 0 + cfg.t_max + 1),
      "max_prompt_bytes": _bad(raw, prompt=long_prompt),
      "field obj_size: shape": _bad(raw, obj_size=raw["obj_size"][..., :2]),
  }
  if (names[0] != raw["asset_name"][0]).any():
    cases["asset_name must list|not used in the prompt"] = _bad(raw, asset_name=names)
  for match, bad in cases.items():
    for run in (lambda: pack.pack_episode(bad, 0, reqs[0], 0, cfg),
                lambda: pack.pack_shard([(bad, 0, reqs[0], 0)], cfg)):
      with pytest.raises(schema.SchemaError, match=match):
        run()


def _zarr_write(root, arrays):
  """The shard as zarr's own API writes it (the write path before the direct writer): small fields
  always store their one chunk, image-sized (sharded) fields skip all-zero chunks."""
  group = zarr.open_group(str(root), mode="w", zarr_format=3)
  for field, a in arrays.items():
    kw = store._array_kwargs(a.shape, a.dtype)
    z = group.create_array(field, shape=a.shape, dtype=a.dtype, compressors=store._compressor(a.dtype),
                           config={"write_empty_chunks": "shards" not in kw}, **kw)
    z[...] = a
  group.attrs["num_episodes"] = int(next(iter(arrays.values())).shape[0])


def _files(root):
  return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _assert_zarrs_bytes(tmp_path, arrays, index=4):
  _zarr_write(tmp_path / "by-zarr", arrays)
  (tmp_path / "ds").mkdir()
  entry = store.write_shard(tmp_path / "ds", index, arrays)
  shard = tmp_path / "ds" / store.shard_name(index)
  assert not (tmp_path / "ds" / f".tmp-{store.shard_name(index)}").exists()
  want, got = _files(tmp_path / "by-zarr"), _files(shard)
  assert sorted(got) == sorted(want)
  assert [k for k in want if got[k] != want[k]] == []
  n = len(next(iter(arrays.values())))
  assert entry == {"name": store.shard_name(index), "num_episodes": n,
                   "checksum": store.content_checksum(arrays), "bytes": sum(map(len, got.values()))}
  group = zarr.open_group(str(shard), mode="r")
  for name, a in arrays.items():
    np.testing.assert_array_equal(group[name][...], a, err_msg=name)
  return got


@pytest.mark.parametrize("store_rgb", [False, True])
def test_write_shard_writes_zarrs_bytes(tmp_path, store_rgb):
  cfg = schema.DataConfig(store_rgb=store_rgb)
  raw, reqs = _batch(cfg, range(2), TASKS[:3])  # 6 episodes: a Morton order that is not C order
  arrays = pack.pack_shard([(raw, b, r, 0) for b, r in enumerate(reqs)], cfg)
  got = _assert_zarrs_bytes(tmp_path, arrays)
  # the unused frame and asset slots are not stored: the frame fields' files hold only the used
  # (episode, frame) chunks, listed in the shard index; the others are marked empty
  frames = int((arrays["num_steps"] + 1).sum())
  key = "seg/c/" + "/".join(["0"] * arrays["seg"].ndim)
  slots = arrays["seg"].shape[0] * arrays["seg"].shape[1]
  index = np.frombuffer(got[key][-(slots * 16 + 4):-4], "<u8")
  stored = (index.reshape(-1, 2)[:, 1] != np.iinfo(np.uint64).max).reshape(arrays["seg"].shape[:2])
  used = np.arange(cfg.t_max + 1)[None] <= arrays["num_steps"][:, None]
  assert stored.sum() == frames and (stored == used).all()


def test_write_shard_omits_an_all_zero_field_and_stores_a_nonzero_padding_byte(tmp_path):
  cfg = schema.DataConfig(store_rgb=True)
  raw, reqs = _batch(cfg, range(1), TASKS[:3])
  arrays = pack.pack_shard([(raw, b, r, 0) for b, r in enumerate(reqs)], cfg)
  arrays["asset_rgb"][...] = 0  # no file at all, as zarr writes none
  t = int(arrays["num_steps"][1]) + 2  # a padding frame of episode 1
  arrays["rgb"][1, t, 0, 5, 7, 1] = 9  # is stored: not all zero
  got = _assert_zarrs_bytes(tmp_path, arrays)
  assert not any(k.startswith("asset_rgb/c/") for k in got)
  before = store.content_checksum(arrays)
  arrays["rgb"][1, t, 0, 5, 7, 1] = 0
  assert store.content_checksum(arrays) != before


def test_content_checksum_is_sha256_over_chunk_digests():
  import hashlib
  cfg = schema.DataConfig(store_rgb=False)
  raw, reqs = _batch(cfg, range(1), TASKS[:2])
  arrays = pack.pack_shard([(raw, b, r, 0) for b, r in enumerate(reqs)], cfg)
  h = hashlib.sha256()
  for name in sorted(arrays):
    a = arrays[name]
    h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
    chunks = store._array_kwargs(a.shape, a.dtype)["chunks"]
    for idx in np.ndindex(*(s // c for s, c in zip(a.shape, chunks))):
      block = a[tuple(slice(i * c, (i + 1) * c) for i, c in zip(idx, chunks))]
      h.update(hashlib.sha256(np.ascontiguousarray(block).tobytes()).digest())
  assert store.content_checksum(arrays) == h.hexdigest()


def test_write_shard_checksum_of_noncontiguous_arrays(tmp_path):
  cfg = schema.DataConfig(store_rgb=False)
  raw, reqs = _batch(cfg, range(1), TASKS[:2])
  arrays = pack.pack_shard([(raw, b, r, 0) for b, r in enumerate(reqs)] * 2, cfg)
  strided = {k: a[::2] for k, a in arrays.items()}
  entry = store.write_shard(tmp_path, 0, strided)
  assert entry["checksum"] == store.content_checksum(strided)
  group = zarr.open_group(str(tmp_path / store.shard_name(0)), mode="r")
  np.testing.assert_array_equal(group["seg"][...], strided["seg"])


def test_pack_shard_checks_compact_row_indices():
  cfg = schema.DataConfig(store_rgb=False)
  raw, reqs = _batch(cfg, range(1), TASKS[:2])
  dev = _with_device_views(raw, reqs, cfg)
  seg = dev["seg"]
  dev["seg"] = PerEpisode(seg.rows, [seg.index[0], [len(seg.rows)]], seg.item_shape)
  with pytest.raises(schema.SchemaError, match="field seg: episode rows .* out of range"):
    pack.pack_shard([(dev, b, r, 0) for b, r in enumerate(reqs)], cfg)
  # rows of another dtype are cast, as pack_episode casts them
  dev["seg"] = PerEpisode(seg.rows.astype(np.int32), seg.index, seg.item_shape)
  refs = [(dev, b, r, 0) for b, r in enumerate(reqs)]
  _assert_same(pack.pack_shard(refs, cfg), _stacked(refs, cfg))
