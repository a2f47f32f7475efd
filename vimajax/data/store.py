"""Writing a demonstration dataset: zarr shards and the manifest (packing: `vimajax.data.pack`).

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

import contextlib
import fcntl
import functools
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import google_crc32c
import numpy as np
import zarr
from zarr.codecs import BloscCodec, BytesCodec, Crc32cCodec, ShardingCodec, ShardingCodecIndexLocation

from vimajax.data import schema

FORMAT, FORMAT_VERSION = "vimajax.demos", 1
MANIFEST, SUMMARY, LOCK = "manifest.json", "summary.json", ".lock"
_BIG_FIELD_BYTES = 16 * 1024  # per-episode size from which a field is chunked one episode per chunk


class DatasetError(RuntimeError):
  """A dataset directory is unusable for the requested operation."""


def shard_name(i: int) -> str:
  return f"shard-{i:05d}"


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


def _array_kwargs(shape: tuple, dtype: np.dtype) -> dict:
  """zarr create_array chunking of a field with leading episode axis."""
  n = shape[0]
  per_episode = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize // max(n, 1)
  if per_episode >= _BIG_FIELD_BYTES:
    return dict(chunks=(1,) + tuple(shape[1:]), shards=tuple(shape))
  return dict(chunks=tuple(shape))


@functools.lru_cache(maxsize=8)
def _shard_layout(fields: tuple) -> tuple[dict[str, bytes], dict[str, tuple]]:
  """fields = ((name, shape, dtype str), ...) -> (every zarr.json of such a shard, relative path ->
  bytes, as zarr writes them) and per field (chunk file path, numcodecs Blosc, sharded).

  zarr itself creates the group once per layout; write_shard then writes the same metadata and
  encodes the chunks with zarr's own Blosc configuration, without zarr's per-chunk async pipeline
  (which cost more than the compression, and runs on zarr's one event-loop thread for all
  writers). tests/test_store_pack.py checks the files are byte-identical to zarr's."""
  tmp = Path(tempfile.mkdtemp(prefix="vimajax-layout-"))
  try:
    group = zarr.open_group(str(tmp), mode="w", zarr_format=3)
    codecs = {}
    for name, shape, dtype in fields:
      # write_empty_chunks: every chunk is stored (zarr's default compares each chunk with the
      # fill value, which cost ~8x the compression; an all-zero chunk compresses to a few bytes)
      z = group.create_array(name, shape=shape, dtype=dtype, compressors=_compressor(dtype),
                             config={"write_empty_chunks": True}, **_array_kwargs(shape, dtype))
      chain = z.metadata.codecs
      sharded = isinstance(chain[0], ShardingCodec)
      if sharded:
        sc = chain[0]
        if (sc.index_location != ShardingCodecIndexLocation.end or len(sc.index_codecs) != 2
            or not isinstance(sc.index_codecs[1], Crc32cCodec)):
          raise DatasetError(f"unexpected zarr shard index codecs {sc.index_codecs}")
        chain = sc.codecs
      if len(chain) != 2 or not isinstance(chain[0], BytesCodec) or not isinstance(chain[1], BloscCodec):
        raise DatasetError(f"unexpected zarr codec chain for {name}: {chain}")
      codecs[name] = (z.metadata.encode_chunk_key((0,) * len(shape)), chain[1]._blosc_codec, sharded)
    group.attrs["num_episodes"] = int(fields[0][1][0])
    meta = {str(f.relative_to(tmp)): f.read_bytes() for f in tmp.rglob("zarr.json")}
  finally:
    shutil.rmtree(tmp, ignore_errors=True)
  return meta, codecs


def _encode_field(a: np.ndarray, codec, sharded: bool, h) -> list:
  """Chunk file contents (a list of byte strings) of one field; feeds `h` the field's bytes in the
  order of content_checksum (each chunk while it is in cache)."""
  if not sharded:
    flat = a.reshape(-1).view(np.uint8)
    h.update(memoryview(flat))
    return [codec.encode(flat)]
  parts = []
  for i in range(a.shape[0]):  # chunks along the episode axis: Morton order = index order
    flat = a[i].reshape(-1).view(np.uint8)
    parts.append(codec.encode(flat))
    h.update(memoryview(flat))
  lengths = np.array([len(x) for x in parts], np.uint64)
  index = np.stack([np.cumsum(lengths) - lengths, lengths], -1).astype("<u8").tobytes()
  return parts + [index, np.array([google_crc32c.value(index)], "<u4").tobytes()]


def write_shard(root: Path, index: int, arrays: dict[str, np.ndarray]) -> dict:
  """Write one shard atomically (temp dir + rename). Returns its manifest entry (sans state).

  The zarr v3 layout is zarr's own (see _shard_layout); the checksum is content_checksum(arrays),
  computed while encoding."""
  name = shard_name(index)
  tmp = root / f".tmp-{name}"
  shutil.rmtree(tmp, ignore_errors=True)
  n = None
  for field, a in arrays.items():
    n = a.shape[0] if n is None else n
    if a.shape[0] != n:
      raise schema.SchemaError(f"field {field} has {a.shape[0]} episodes, expected {n}")
  meta, codecs = _shard_layout(tuple((k, a.shape, a.dtype.str) for k, a in arrays.items()))
  files = dict(meta)
  h = hashlib.sha256()
  for field in sorted(arrays):
    a = np.ascontiguousarray(arrays[field])
    if a.dtype.byteorder == ">":
      raise schema.SchemaError(f"field {field}: big-endian {a.dtype} (the chunks are stored little-endian)")
    h.update(f"{field}|{a.dtype.str}|{a.shape}|".encode())
    key, codec, sharded = codecs[field]
    files[f"{field}/{key}"] = _encode_field(a, codec, sharded, h)
  size = 0
  for rel, data in files.items():
    path = tmp / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
      if isinstance(data, bytes):
        data = [data]
      for part in data:
        f.write(part)
        size += len(part)
  final = root / name
  if final.exists():
    shutil.rmtree(final)
  os.rename(tmp, final)
  _fsync_dir(root)
  return {"name": name, "num_episodes": int(n), "checksum": h.hexdigest(), "bytes": size}


def _fsync_dir(path: Path) -> None:
  fd = os.open(path, os.O_RDONLY)
  try:
    os.fsync(fd)
  finally:
    os.close(fd)


# ----------------------------------------------------------------------------- manifest


def write_json_atomic(path: Path, obj: dict) -> None:
  tmp = path.with_name(path.name + ".tmp")
  text = json.dumps(obj, indent=1, sort_keys=False)  # json.dump's text; 3x faster than its many writes
  with open(tmp, "w") as f:
    f.write(text)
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
