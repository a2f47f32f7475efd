"""Writing a demonstration dataset: zarr shards and the manifest (packing: `vimajax.data.pack`).

Layout of a dataset directory:
  manifest.json      format, schema (fields, shapes, dtypes), identity arguments, versions, and one
                     entry per committed shard (episode counts, content checksum, resume state)
  shard-00000/       a zarr v3 group: one array per field of `schema.field_specs`, leading axis =
                     episodes of the shard; image-sized fields are stored with the zarr sharding
                     codec (one file per array), chunked one (episode, frame or asset slot) per
                     chunk (all-zero chunks, the unused padding slots, are not stored); small
                     fields as one chunk; Blosc/zstd compression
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

# 2: image-sized fields chunked per (episode, slot) with empty chunks omitted, and the checksum over
# per-chunk digests (1: one chunk per episode, sha256 over the bytes)
FORMAT, FORMAT_VERSION = "vimajax.demos", 2
MANIFEST, SUMMARY, LOCK = "manifest.json", "summary.json", ".lock"
_BIG_FIELD_BYTES = 16 * 1024  # per-episode size from which a field is sharded (one file)
_SLOT_CHUNK_BYTES = 16 * 1024  # per-slot size from which a sharded field is chunked per slot


class DatasetError(RuntimeError):
  """A dataset directory is unusable for the requested operation."""


def shard_name(i: int) -> str:
  return f"shard-{i:05d}"


# ----------------------------------------------------------------------------- shards


def _chunk_rows(a: np.ndarray) -> np.ndarray:
  """The chunks of a field (the chunking of `_array_kwargs`) as rows of bytes [num_chunks,
  chunk_bytes], chunk grid in C order. A view when `a` is C-contiguous."""
  chunks = _array_kwargs(a.shape, a.dtype)["chunks"]
  per_chunk = int(np.prod(chunks, dtype=np.int64))
  flat = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
  return flat.reshape(a.size // max(per_chunk, 1) if a.size else 0, per_chunk * a.dtype.itemsize)


def _nonzero_rows(rows: np.ndarray) -> np.ndarray:
  """bool [num_chunks]: the chunk holds a nonzero byte (all-zero chunks, the padding of frames and
  assets an episode does not use, are not stored: zarr reads them as the fill value 0)."""
  if rows.shape[1] % 8 == 0:
    return rows.view(np.uint64).any(axis=1)
  return rows.any(axis=1)


@functools.lru_cache(maxsize=64)
def _zero_digest(num_bytes: int) -> bytes:
  return hashlib.sha256(bytes(num_bytes)).digest()


def _chunk_digest(row: np.ndarray, nonzero: bool) -> bytes:
  return hashlib.sha256(memoryview(row)).digest() if nonzero else _zero_digest(row.shape[0])


def _field_header(name: str, a: np.ndarray) -> bytes:
  return f"{name}|{a.dtype.str}|{a.shape}|".encode()


def content_checksum(arrays: dict[str, np.ndarray]) -> str:
  """sha256 over the decoded contents in sorted field order: per field its name, dtype and shape,
  then the sha256 of each chunk's bytes in chunk-grid C order (so an all-zero padding chunk costs a
  cached digest, not a pass of sha256 over its bytes). Independent of the compression."""
  h = hashlib.sha256()
  for name in sorted(arrays):
    a = arrays[name]
    h.update(_field_header(name, a))
    rows = _chunk_rows(a)
    for row, nonzero in zip(rows, _nonzero_rows(rows)):
      h.update(_chunk_digest(row, bool(nonzero)))
  return h.hexdigest()


def _compressor(dtype: np.dtype) -> BloscCodec:
  shuffle = "noshuffle" if np.dtype(dtype).itemsize == 1 else "shuffle"
  # zstd level 1: about 2x the encode speed of level 3 on the padded image fields (217 vs 109
  # MiB/s per thread, measured on the dev CPU), which bound the writer at GPU generation rates
  return BloscCodec(cname="zstd", clevel=1, shuffle=shuffle)


def _array_kwargs(shape: tuple, dtype: np.dtype) -> dict:
  """zarr create_array chunking of a field with leading episode axis. An image-sized field is
  sharded (one file) and chunked one (episode, frame or asset slot) per chunk when a slot holds at
  least _SLOT_CHUNK_BYTES (the images and the crops), so the slots an episode leaves empty are not
  stored, compressed or hashed; else one episode per chunk. A small field is one chunk. (Through
  zarr a chunk read costs ~0.25 ms on the dev CPU, so zarr reads an episode's crops in 17 + 8
  chunks slower than in 2; vimajax.data.shard_file's direct reads cost ~20 us a chunk.)"""
  n = shape[0]
  itemsize = np.dtype(dtype).itemsize
  per_episode = int(np.prod(shape, dtype=np.int64)) * itemsize // max(n, 1)
  if per_episode < _BIG_FIELD_BYTES:
    return dict(chunks=tuple(shape))
  per_slot = int(np.prod(shape[2:], dtype=np.int64)) * itemsize if len(shape) >= 3 else 0
  lead = (1, 1) if per_slot >= _SLOT_CHUNK_BYTES else (1,)
  return dict(chunks=lead + tuple(shape[len(lead):]), shards=tuple(shape))


def _write_empty_chunks(shape: tuple, dtype: np.dtype) -> bool:
  """zarr's write_empty_chunks per field: small fields always store their chunk; sharded fields
  skip all-zero chunks (the fill value)."""
  return "shards" not in _array_kwargs(shape, dtype)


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
      # write_empty_chunks: a small field's one chunk is always stored; a sharded field's all-zero
      # chunks are not (write_shard finds them with one vectorised test per field; zarr's own
      # per-chunk comparison with the fill value cost ~8x the compression)
      z = group.create_array(name, shape=shape, dtype=dtype, compressors=_compressor(dtype),
                             config={"write_empty_chunks": _write_empty_chunks(shape, dtype)},
                             **_array_kwargs(shape, dtype))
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


@functools.lru_cache(maxsize=16)
def _morton_rows(chunks_per_shard: tuple) -> np.ndarray:
  """The C-order chunk numbers of a shard in zarr's Morton order (the order of its chunk bytes)."""
  from zarr.core.indexing import morton_order_iter
  order = morton_order_iter(chunks_per_shard)
  return np.array([np.ravel_multi_index(c, chunks_per_shard) for c in order], np.int64)


def _encode_field(name: str, a: np.ndarray, codec, sharded: bool, h) -> list | None:
  """Chunk file contents (a list of byte strings; None: no file, every chunk is the fill value) of
  one field, as zarr writes them; feeds `h` the field's part of content_checksum."""
  h.update(_field_header(name, a))
  rows = _chunk_rows(a)
  if not sharded:
    h.update(_chunk_digest(rows[0], True))
    return [codec.encode(rows[0])]
  nonzero = _nonzero_rows(rows)
  parts = {}
  for r, (row, nz) in enumerate(zip(rows, nonzero)):
    h.update(_chunk_digest(row, bool(nz)))
    if nz:
      parts[r] = codec.encode(row)
  if not parts:
    return None
  chunks = _array_kwargs(a.shape, a.dtype)["chunks"]
  grid = tuple(s // c for s, c in zip(a.shape, chunks))
  index = np.full((len(rows), 2), np.iinfo(np.uint64).max, np.uint64)
  out, start = [], 0
  for r in _morton_rows(grid):
    if r in parts:
      index[r] = start, len(parts[r])
      start += len(parts[r])
      out.append(parts[r])
  index = index.astype("<u8").tobytes()
  return out + [index, np.array([google_crc32c.value(index)], "<u4").tobytes()]


def write_shard(root: Path, index: int, arrays: dict[str, np.ndarray]) -> dict:
  """Write one shard atomically (temp dir + rename). Returns its manifest entry (sans state).

  The zarr v3 layout is zarr's own (see _shard_layout), all-zero chunks of image-sized fields
  omitted as zarr omits them; the checksum is content_checksum(arrays), computed while encoding."""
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
    a = arrays[field]
    if a.dtype.byteorder == ">":
      raise schema.SchemaError(f"field {field}: big-endian {a.dtype} (the chunks are stored little-endian)")
    key, codec, sharded = codecs[field]
    data = _encode_field(field, a, codec, sharded, h)
    if data is not None:
      files[f"{field}/{key}"] = data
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
                       f"(this code reads {FORMAT_VERSION}); generate it anew: python -m "
                       f"vimajax.gen with another --out, or after deleting {Path(root)}")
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
