"""Writing a demonstration dataset: packing source output, zarr shards, the manifest.

Layout of a dataset directory:
  manifest.json      format, schema (fields, shapes, dtypes), identity arguments, versions, and one
                     entry per committed shard (episode counts, content checksum, resume state)
  shard-00000/       a zarr v3 group: one array per field of `schema.field_specs`, leading axis =
                     episodes of the shard; image-sized fields are chunked one episode per chunk and
                     stored with the zarr sharding codec (one file per array), small fields as one
                     chunk; Blosc/zstd compression
  summary.json       written when the dataset is complete
A shard is written into `.tmp-shard-XXXXX`, renamed into place, then recorded by rewriting the
manifest atomically (`os.replace`). A shard directory that the manifest does not list is debris of
an interrupted run and is removed on resume. No pickle anywhere.
"""
from __future__ import annotations

import asyncio
import contextlib
import fcntl
import hashlib
import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec
from zarr.core.sync import sync

from vimajax.data import objects, schema
from vimajax.layout import SEG_FIRST_OBJECT

FORMAT, FORMAT_VERSION = "vimajax.demos", 1
MANIFEST, SUMMARY, LOCK = "manifest.json", "summary.json", ".lock"
_BIG_FIELD_BYTES = 16 * 1024  # per-episode size from which a field is chunked one episode per chunk
_PLACEHOLDER_RE = re.compile(rb"\{([^{}]+)\}")


class DatasetError(RuntimeError):
  """A dataset directory is unusable for the requested operation."""


def shard_name(i: int) -> str:
  return f"shard-{i:05d}"


# ----------------------------------------------------------------------------- packing


def split_prompt(prompt: str, asset_names: list[str]) -> list[tuple[int, int, int, int]]:
  """Split a prompt into pieces (kind, byte_start, byte_end, asset_slot), as vima-bench §8.5.

  A `{name}` is an image piece exactly when `name` is one of `asset_names` (asset slot = its
  position there); everything else is text. Empty text pieces are dropped. Every asset must be used.
  """
  data = prompt.encode("utf-8")
  pieces, pos, used = [], 0, set()
  for m in _PLACEHOLDER_RE.finditer(data):
    name = m.group(1).decode("utf-8")
    if name not in asset_names:
      continue
    if m.start() > pos:
      pieces.append((schema.PIECE_TEXT, pos, m.start(), -1))
    slot = asset_names.index(name)
    pieces.append((schema.PIECE_IMAGE, m.start(), m.end(), slot))
    used.add(slot)
    pos = m.end()
  if pos < len(data):
    pieces.append((schema.PIECE_TEXT, pos, len(data), -1))
  missing = [n for i, n in enumerate(asset_names) if i not in used]
  if missing:
    raise schema.SchemaError(f"assets {missing} are not used in the prompt {prompt!r}")
  return pieces


def pack_episode(raw: dict, b: int, req: schema.EpisodeRequest, success_index: int,
                 cfg: schema.DataConfig) -> dict[str, np.ndarray]:
  """Episode `b` of a source batch -> every stored field (derived ones computed here)."""
  specs = schema.field_specs(cfg)
  missing = [k for k in schema.SOURCE_FIELDS if k in specs and k not in raw]
  if missing:
    raise schema.SchemaError(f"episode source output lacks {missing}")
  ep = {k: np.asarray(raw[k][b]) for k in schema.SOURCE_FIELDS if k in specs}
  seed, tid, pid, attempt = req.key_ints()
  ep.update(task_id=tid, partition_id=pid, seed=seed, attempt=attempt, success_index=success_index)
  n_steps = int(ep["num_steps"])
  if not 1 <= n_steps <= cfg.t_max:
    raise schema.SchemaError(f"num_steps={n_steps} outside [1, t_max={cfg.t_max}]")
  # prompt and its layout
  data = raw["prompt"][b].encode("utf-8")
  if len(data) > cfg.max_prompt_bytes:
    raise schema.SchemaError(f"prompt of {len(data)} bytes > max_prompt_bytes={cfg.max_prompt_bytes}")
  ep["prompt_bytes"] = np.frombuffer(data.ljust(cfg.max_prompt_bytes, b"\0"), np.uint8)
  ep["prompt_len"] = len(data)
  names_idx = [int(i) for i in ep["asset_name"] if i >= 0]
  if (ep["asset_name"][len(names_idx):] != -1).any() or len(set(names_idx)) != len(names_idx):
    raise schema.SchemaError(f"asset_name must list distinct placeholders first, then -1: {ep['asset_name']}")
  names = [schema.PLACEHOLDER_NAMES[i] for i in names_idx]
  pieces = split_prompt(raw["prompt"][b], names)
  if len(pieces) > cfg.max_pieces:
    raise schema.SchemaError(f"{len(pieces)} prompt pieces > max_pieces={cfg.max_pieces}")
  arr = np.full((cfg.max_pieces, 4), -1, np.int64)
  arr[:len(pieces)] = pieces
  ep["piece_kind"], ep["piece_start"], ep["piece_end"], ep["piece_asset"] = arr.T
  ep["num_pieces"], ep["num_assets"] = len(pieces), len(names)
  # object-centric views of the assets and of every frame, unless the source computed them
  asset_keys = ("asset_bbox", "asset_crop", "asset_obj_mask", "asset_obj_index")
  if all(k in raw for k in asset_keys):
    ep.update({k: np.asarray(raw[k][b]) for k in asset_keys})
  else:
    n_used = len(names)
    views = [objects.object_views(raw["asset_rgb"][b][a], raw["asset_seg"][b][a],
                                  raw["asset_obj_ids"][b][a], cfg.max_objects, cfg.crop)
             for a in range(n_used)]  # padding slots stay empty
    for key, name in zip(("bbox", "crop", "mask", "index"), asset_keys):
      spec = specs[name]
      full = np.full(spec.shape, -1 if key == "index" else 0, spec.dtype)
      if views:
        full[:n_used] = np.stack([v[key] for v in views])
      ep[name] = full
  active = np.asarray(raw["obj_active"][b])
  frames = n_steps + 1
  obs_keys = ("obj_bbox", "obj_crop", "obj_mask", "obj_index")
  if all(k in raw for k in obs_keys):
    ep.update({k: np.asarray(raw[k][b]) for k in obs_keys})
  else:
    ids = np.where(active, SEG_FIRST_OBJECT + np.arange(active.shape[0]), -1)
    view = objects.object_views(raw["rgb"][b][:frames], raw["seg"][b][:frames], ids,
                                cfg.max_objects, cfg.crop)
    for key, name in zip(("bbox", "crop", "mask", "index"), obs_keys):
      full = np.full((cfg.t_max + 1,) + view[key].shape[1:], -1 if key == "index" else 0,
                     view[key].dtype)
      full[:frames] = view[key]
      ep[name] = full
  ep["action_bins"] = schema.discretize_actions({k: ep[k] for k in schema.ACTION_KEYS})
  ep["action_bins"][n_steps:] = 0
  ep["n_objects"] = int(active.sum())
  out = {}
  for name, spec in specs.items():
    v = np.asarray(ep[name])
    if v.shape != spec.shape:
      raise schema.SchemaError(f"field {name}: shape {v.shape} != schema {spec.shape}")
    out[name] = v.astype(spec.dtype, copy=False)
  return out


# ----------------------------------------------------------------------------- shards


def content_checksum(arrays: dict[str, np.ndarray]) -> str:
  """sha256 over the decoded contents (name, dtype, shape, bytes) in sorted field order."""
  h = hashlib.sha256()
  for name in sorted(arrays):
    a = np.ascontiguousarray(arrays[name])
    h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
    h.update(memoryview(a.reshape(-1).view(np.uint8)))  # the same bytes as tobytes(), no copy
  return h.hexdigest()


def _compressor(dtype: np.dtype) -> BloscCodec:
  shuffle = "noshuffle" if np.dtype(dtype).itemsize == 1 else "shuffle"
  # zstd level 1: about 2x the encode speed of level 3 on the padded image fields (217 vs 109
  # MiB/s per thread, measured on the dev CPU), which bound the writer at GPU generation rates
  return BloscCodec(cname="zstd", clevel=1, shuffle=shuffle)


def write_shard(root: Path, index: int, arrays: dict[str, np.ndarray]) -> dict:
  """Write one shard atomically (temp dir + rename). Returns its manifest entry (sans state)."""
  name = shard_name(index)
  tmp = root / f".tmp-{name}"
  shutil.rmtree(tmp, ignore_errors=True)
  group = zarr.open_group(str(tmp), mode="w", zarr_format=3)
  n, made = None, []
  for field, a in arrays.items():
    n = a.shape[0] if n is None else n
    if a.shape[0] != n:
      raise schema.SchemaError(f"field {field} has {a.shape[0]} episodes, expected {n}")
    per_episode = a.nbytes // max(n, 1)
    if per_episode >= _BIG_FIELD_BYTES:
      kw = dict(chunks=(1,) + a.shape[1:], shards=a.shape)
    else:
      kw = dict(chunks=a.shape)
    # write_empty_chunks: zarr's default check of every chunk against the fill value cost ~8x the
    # compression itself (1.5 s vs 0.2 s for a 107 MB rgb field, dev CPU); an all-zero chunk
    # compresses to a few bytes anyway
    made.append((group.create_array(field, shape=a.shape, dtype=a.dtype,
                                    compressors=_compressor(a.dtype),
                                    config={"write_empty_chunks": True}, **kw), a))

  async def write_all():  # all arrays concurrently: zarr's per-call overhead dominates otherwise
    await asyncio.gather(*[z._async_array.setitem(slice(None), a) for z, a in made])
  sync(write_all())
  group.attrs["num_episodes"] = int(n)
  final = root / name
  if final.exists():
    shutil.rmtree(final)
  os.rename(tmp, final)
  _fsync_dir(root)
  return {"name": name, "num_episodes": int(n), "checksum": content_checksum(arrays),
          "bytes": _dir_bytes(final)}


def _dir_bytes(path: Path) -> int:
  return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _fsync_dir(path: Path) -> None:
  fd = os.open(path, os.O_RDONLY)
  try:
    os.fsync(fd)
  finally:
    os.close(fd)


# ----------------------------------------------------------------------------- manifest


def write_json_atomic(path: Path, obj: dict) -> None:
  tmp = path.with_name(path.name + ".tmp")
  with open(tmp, "w") as f:
    json.dump(obj, f, indent=1, sort_keys=False)
    f.flush()
    os.fsync(f.fileno())
  os.replace(tmp, path)
  _fsync_dir(path.parent)


def read_manifest(root: Path) -> dict:
  path = Path(root) / MANIFEST
  if not path.exists():
    raise DatasetError(f"{root} is not a vimajax dataset (no {MANIFEST})")
  with open(path) as f:
    manifest = json.load(f)
  if manifest.get("format") != FORMAT:
    raise DatasetError(f"{path}: format {manifest.get('format')!r} is not {FORMAT!r}")
  if manifest.get("format_version") != FORMAT_VERSION:
    raise DatasetError(f"{path}: format_version {manifest.get('format_version')} unsupported "
                       f"(this code reads {FORMAT_VERSION})")
  return manifest


def new_manifest(identity: dict, cfg: schema.DataConfig, versions: dict) -> dict:
  return {
      "format": FORMAT, "format_version": FORMAT_VERSION,
      "identity": identity, "config": cfg.to_json(),
      "fields": {k: {"shape": list(s.shape), "dtype": s.dtype, "axis": s.axis, "doc": s.doc}
                 for k, s in schema.field_specs(cfg).items()},
      "vocab": {"tasks": list(schema.TASK_NAMES), "partitions": list(schema.PARTITIONS),
                "placeholders": list(schema.PLACEHOLDER_NAMES), "action_bins": list(schema.ACTION_BINS)},
      "versions": versions, "shards": [], "counts": {}, "failed": {}, "num_episodes": 0,
      "complete": False, "runs": [],
  }


@contextlib.contextmanager
def dataset_lock(root: Path):
  """Exclusive advisory lock on the dataset dir (released by the kernel even on kill -9)."""
  root.mkdir(parents=True, exist_ok=True)
  fd = os.open(root / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
  try:
    try:
      fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
      raise DatasetError(f"another process is writing {root}") from None
    yield
  finally:
    os.close(fd)


def clean_debris(root: Path, manifest: dict) -> list[str]:
  """Remove temp shards and shard dirs that the manifest does not list; return what was removed."""
  listed = {s["name"] for s in manifest["shards"]}
  removed = []
  for p in sorted(root.iterdir()):
    if p.is_dir() and (p.name.startswith(".tmp-") or (p.name.startswith("shard-") and p.name not in listed)):
      shutil.rmtree(p)
      removed.append(p.name)
  for s in listed:
    if not (root / s).is_dir():
      raise DatasetError(f"{root}: manifest lists {s} but the directory is missing (corrupt dataset)")
  return removed
