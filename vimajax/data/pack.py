"""Packing source output into the stored fields of a shard (`vimajax.data.store` writes them).

`pack_episode` packs one episode (the reference); `pack_shard` fills each field's shard array
directly from the source batches (what the generator's writer threads run); both derive the prompt
layout (`split_prompt`, vima-bench §8.5), the object-centric views when the source did not compute
them, and the discretised actions.
"""
from __future__ import annotations

import re

import numpy as np

from vimajax.data import objects, schema
from vimajax.layout import SEG_FIRST_OBJECT
from vimajax.per_episode import take_rows

_PLACEHOLDER_RE = re.compile(rb"\{([^{}]+)\}")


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


_ASSET_VIEW_KEYS = ("asset_bbox", "asset_crop", "asset_obj_mask", "asset_obj_index")
_FRAME_VIEW_KEYS = ("obj_bbox", "obj_crop", "obj_mask", "obj_index")
_VIEW_PARTS = ("bbox", "crop", "mask", "index")  # objects.object_views keys, in the order above


def _prompt_fields(prompt: str, asset_name: np.ndarray, cfg: schema.DataConfig) -> dict:
  """The prompt string and its asset slots -> prompt_bytes/len, the piece table, num_assets."""
  data = prompt.encode("utf-8")
  if len(data) > cfg.max_prompt_bytes:
    raise schema.SchemaError(f"prompt of {len(data)} bytes > max_prompt_bytes={cfg.max_prompt_bytes}")
  names_idx = [int(i) for i in asset_name if i >= 0]
  if (asset_name[len(names_idx):] != -1).any() or len(set(names_idx)) != len(names_idx):
    raise schema.SchemaError(f"asset_name must list distinct placeholders first, then -1: {asset_name}")
  names = [schema.PLACEHOLDER_NAMES[i] for i in names_idx]
  pieces = split_prompt(prompt, names)
  if len(pieces) > cfg.max_pieces:
    raise schema.SchemaError(f"{len(pieces)} prompt pieces > max_pieces={cfg.max_pieces}")
  arr = np.full((cfg.max_pieces, 4), -1, np.int64)
  arr[:len(pieces)] = pieces
  out = {"prompt_bytes": np.frombuffer(data.ljust(cfg.max_prompt_bytes, b"\0"), np.uint8),
         "prompt_len": len(data), "num_pieces": len(pieces), "num_assets": len(names)}
  out["piece_kind"], out["piece_start"], out["piece_end"], out["piece_asset"] = arr.T
  return out


def _host_asset_views(raw: dict, b: int, n_used: int, cfg: schema.DataConfig) -> dict:
  """Object views of the used asset slots, computed on the host (padding slots stay empty)."""
  specs = schema.field_specs(cfg)
  views = [objects.object_views(raw["asset_rgb"][b][a], raw["asset_seg"][b][a],
                                raw["asset_obj_ids"][b][a], cfg.max_objects, cfg.crop)
           for a in range(n_used)]
  out = {}
  for key, name in zip(_VIEW_PARTS, _ASSET_VIEW_KEYS):
    spec = specs[name]
    full = np.full(spec.shape, -1 if key == "index" else 0, spec.dtype)
    if views:
      full[:n_used] = np.stack([v[key] for v in views])
    out[name] = full
  return out


def _host_frame_views(raw: dict, b: int, frames: int, active: np.ndarray,
                      cfg: schema.DataConfig) -> dict:
  """Object views of frames 0..frames-1, computed on the host; later frames padded."""
  ids = np.where(active, SEG_FIRST_OBJECT + np.arange(active.shape[0]), -1)
  view = objects.object_views(raw["rgb"][b][:frames], raw["seg"][b][:frames], ids,
                              cfg.max_objects, cfg.crop)
  out = {}
  for key, name in zip(_VIEW_PARTS, _FRAME_VIEW_KEYS):
    full = np.full((cfg.t_max + 1,) + view[key].shape[1:], -1 if key == "index" else 0,
                   view[key].dtype)
    full[:frames] = view[key]
    out[name] = full
  return out


def _check_num_steps(n_steps: int, cfg: schema.DataConfig) -> None:
  if not 1 <= n_steps <= cfg.t_max:
    raise schema.SchemaError(f"num_steps={n_steps} outside [1, t_max={cfg.t_max}]")


def _check_source_fields(raw: dict, specs: dict) -> None:
  missing = [k for k in schema.SOURCE_FIELDS if k in specs and k not in raw]
  if missing:
    raise schema.SchemaError(f"episode source output lacks {missing}")


def pack_episode(raw: dict, b: int, req: schema.EpisodeRequest, success_index: int,
                 cfg: schema.DataConfig) -> dict[str, np.ndarray]:
  """Episode `b` of a source batch -> every stored field (derived ones computed here).

  The one-episode reference of `pack_shard` (which the writer uses)."""
  specs = schema.field_specs(cfg)
  _check_source_fields(raw, specs)
  ep = {k: np.asarray(raw[k][b]) for k in schema.SOURCE_FIELDS if k in specs}
  seed, tid, pid, attempt = req.key_ints()
  ep.update(task_id=tid, partition_id=pid, seed=seed, attempt=attempt, success_index=success_index)
  n_steps = int(ep["num_steps"])
  _check_num_steps(n_steps, cfg)
  ep.update(_prompt_fields(raw["prompt"][b], ep["asset_name"], cfg))
  # object-centric views of the assets and of every frame, unless the source computed them
  if all(k in raw for k in _ASSET_VIEW_KEYS):
    ep.update({k: np.asarray(raw[k][b]) for k in _ASSET_VIEW_KEYS})
  else:
    ep.update(_host_asset_views(raw, b, ep["num_assets"], cfg))
  active = np.asarray(raw["obj_active"][b])
  if all(k in raw for k in _FRAME_VIEW_KEYS):
    ep.update({k: np.asarray(raw[k][b]) for k in _FRAME_VIEW_KEYS})
  else:
    ep.update(_host_frame_views(raw, b, n_steps + 1, active, cfg))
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


def _compact_rows(name: str, field, dtype: np.dtype):
  """(name, rows, index, fill) of a compact source field (vimajax.per_episode.PerEpisode: episode b
  is rows[index[b]] padded with fill); None: copy field[b] (a plain array, or rows of another
  dtype or row shape)."""
  rows, index = getattr(field, "rows", None), getattr(field, "index", None)
  if rows is None or index is None:
    return None
  if rows.dtype != dtype or tuple(rows.shape[1:]) != tuple(field.shape[2:]):
    return None  # copied through field[b], which casts
  return name, rows, index, field.fill


def _fill_row(dst: np.ndarray, compact, b: int) -> None:
  """dst[...] = episode b of a compact field, without a temporary."""
  name, rows, index, fill = compact
  idx = index[b]
  n = len(idx)
  if n:
    if n > len(dst) or min(idx) < 0 or max(idx) >= len(rows):
      raise schema.SchemaError(f"field {name}: episode rows {list(idx)} out of range for "
                               f"{len(rows)} rows and {len(dst)} slots")
    take_rows(rows, idx, dst[:n])  # in range: checked above
  dst[n:] = fill


def _field_shape(x) -> tuple:
  return tuple(x.shape) if hasattr(x, "shape") else np.shape(x)


def _reusable(out, specs: dict, n: int) -> bool:
  return isinstance(out, dict) and out.keys() == specs.keys() and all(
      out[k].shape == (n,) + s.shape and out[k].dtype == np.dtype(s.dtype) and out[k].flags.c_contiguous
      for k, s in specs.items())


def pack_shard(refs: list, cfg: schema.DataConfig, out: dict | None = None) -> dict[str, np.ndarray]:
  """Episodes refs = [(raw, b, req, success_index), ...] (raw: a source batch; refs may mix
  batches) -> every stored field with a leading episode axis: exactly np.stack of pack_episode
  over refs, filled in place (one copy per field and episode, no per-episode arrays).

  out: the result of an earlier call (same cfg and len(refs)) to overwrite, which saves
  allocating and page-faulting ~4 MB per episode; anything else is ignored. Raises the
  SchemaErrors of pack_episode."""
  specs = schema.field_specs(cfg)
  n = len(refs)
  if n == 0:
    raise schema.SchemaError("a shard needs at least one episode")
  arrays = out if _reusable(out, specs, n) else {
      k: np.empty((n,) + s.shape, s.dtype) for k, s in specs.items()}
  copied = [k for k in schema.SOURCE_FIELDS if k in specs]
  seen = {}  # id(raw) -> ({field: _compact_rows}, asset views in raw, frame views in raw)
  n_steps = np.empty(n, np.int64)
  for i, (raw, b, req, success_index) in enumerate(refs):
    if id(raw) not in seen:
      _check_source_fields(raw, specs)
      has_assets = all(k in raw for k in _ASSET_VIEW_KEYS)
      has_frames = all(k in raw for k in _FRAME_VIEW_KEYS)
      used = copied + list(_ASSET_VIEW_KEYS) * has_assets + list(_FRAME_VIEW_KEYS) * has_frames
      for k in used:
        if _field_shape(raw[k])[1:] != specs[k].shape:
          raise schema.SchemaError(f"field {k}: shape {_field_shape(raw[k])[1:]} != schema {specs[k].shape}")
      compact = {k: _compact_rows(k, raw[k], np.dtype(specs[k].dtype)) for k in used}
      seen[id(raw)] = (compact, has_assets, has_frames)
    compact, has_assets, has_frames = seen[id(raw)]
    n_steps[i] = int(raw["num_steps"][b])
    _check_num_steps(int(n_steps[i]), cfg)
    row = _prompt_fields(raw["prompt"][b], np.asarray(raw["asset_name"][b]), cfg)
    row["seed"], row["task_id"], row["partition_id"], row["attempt"] = req.key_ints()
    row["success_index"] = success_index
    active = np.asarray(raw["obj_active"][b])
    row["n_objects"] = int(active.sum())
    if not has_assets:
      row.update(_host_asset_views(raw, b, row["num_assets"], cfg))
    if not has_frames:
      row.update(_host_frame_views(raw, b, int(n_steps[i]) + 1, active, cfg))
    for k, v in row.items():
      arrays[k][i] = v
    for k, c in compact.items():
      if c is None:
        arrays[k][i] = raw[k][b]
      else:
        _fill_row(arrays[k][i], c, b)
  bins = schema.discretize_actions({k: arrays[k] for k in schema.ACTION_KEYS})
  bins[np.arange(cfg.t_max)[None, :] >= n_steps[:, None]] = 0
  arrays["action_bins"][...] = bins
  return arrays
