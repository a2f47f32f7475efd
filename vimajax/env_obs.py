"""Host-side observation dicts of `vimajax.env` in VIMA-Bench's structure (vima-bench §8-§9).

Images come from a `render(layout, qpos, mode)` callable (`vimajax.render.CpuRenderer.render_one`)
and are relabelled to VIMA's segmentation ids: plane 0, table 1, objects from 5 with suction / 4
with the spatula in slot order, 255 empty; a prompt object image shows object 0 on white, a prompt
scene objects 2, 3, ... Every function takes ONE host (numpy) episode or layout.
"""
from __future__ import annotations

import numpy as np

from vimajax import layout as L
from vimajax.assets import encyclopedia as enc
from vimajax.env_spec import POS_HIGH, POS_LOW, VIEWS
from vimajax.tasks import prompts as pr


def first_object_id(layout) -> int:
  """VIMA's id of the first object: 4 with the spatula, 5 with suction."""
  return 4 if int(layout.ee) == L.SPATULA else 5


def seg_lut(active, first: int) -> np.ndarray:
  """uint8 [256] vimajax segmentation id -> VIMA id (slot i -> first + rank among active)."""
  lut = np.arange(256, dtype=np.uint8)
  rank = np.cumsum(active) - 1
  for s in range(active.shape[0]):
    lut[L.SEG_FIRST_OBJECT + s] = first + rank[s] if active[s] else L.SEG_EMPTY
  return lut


def obj_entry(obj_id, t, x, with_info: bool = False) -> dict:
  """A prompt asset's `obj_info` entry, or (with_info) a `meta_info["obj_id_to_info"]` value."""
  o, tex = enc.OBJECTS[int(t)], enc.TEXTURES[int(x)]
  if not with_info:
    return {"obj_id": int(obj_id), "obj_name": o.name, "obj_color": tex.name}
  return {"obj_name": o.name, "obj_assets": None, "obj_size_range": {"low": o.size_low,
          "high": o.size_high}, "obj_from_template": o.size_follows_sample,
          "obj_replace_fn": None, "obj_pose_transform_fn": None, "obj_alias": list(o.aliases),
          "obj_novel_name": list(o.novel_names), "obj_template_file": None,
          "obj_symmetry": o.symmetry, "obj_profile": o.profile, "texture_name": tex.name,
          "texture_color_value": tex.rgb, "texture_texture_asset": None,
          "texture_alias": None, "texture_novel_name": None}


def meta_info(layout, modalities, seed: int) -> dict:
  """§9.3 `env.meta_info` of one host layout."""
  spatula = int(layout.ee) == L.SPATULA
  first = first_object_id(layout)
  act = np.flatnonzero(layout.active)
  return {
      "end_effector_type": "spatula" if spatula else "suction",
      "n_objects": int(act.size), "difficulty": "easy", "views": list(VIEWS),
      "modalities": list(modalities), "seed": seed,
      "action_bounds": {"low": POS_LOW.copy(), "high": POS_HIGH.copy()},
      "robot_components": [2, 3] if spatula else [2, 3, 4],
      "obj_id_to_info": {first + r: obj_entry(0, layout.obj_type[s], layout.texture[s], True)
                         for r, s in enumerate(act)}}


def chw(img) -> np.ndarray:
  """uint8 [H, W, 3] -> [3, H, W] (VIMA's rgb layout)."""
  return np.ascontiguousarray(np.moveaxis(img, -1, 0))


def prompt_assets(render, episode) -> dict:
  """§8.2 `env.prompt_assets` of one host episode."""
  out = {}
  for name, (kind, lay) in pr.placeholders(episode).items():
    img = render(lay, None, kind)
    act = np.flatnonzero(lay.active)
    lut = np.full(256, L.SEG_EMPTY, np.uint8)
    first = 0 if kind == "object" else 2
    if kind == "scene":  # object images have no plane or table (§8.3)
      lut[[L.SEG_PLANE, L.SEG_TABLE]] = [L.SEG_PLANE, L.SEG_TABLE]
    for r, s in enumerate(act):
      lut[L.SEG_FIRST_OBJECT + s] = first + r
    info = [obj_entry(first + r, lay.obj_type[s], lay.texture[s]) for r, s in enumerate(act)]
    out[name] = {"rgb": {v: chw(img["rgb"][v]) for v in VIEWS},
                 "segm": {**{v: lut[img["segm"][v]] for v in VIEWS},
                          "obj_info": info[0] if kind == "object" else info},
                 "placeholder_type": kind}
  return out


def observation(render, layouts, luts, qpos, modalities) -> dict:
  """The batched obs dict: layouts / luts lists of B, qpos [B, nq] ->
  {"rgb": {view: uint8 [B, 3, H, W]}, "segm": {view: uint8 [B, H, W]}, "ee": int64 [B]}."""
  rgb = {v: [] for v in VIEWS}
  seg = {v: [] for v in VIEWS}
  for lay, lut, q in zip(layouts, luts, qpos):
    out = render(lay, q, "obs")
    for v in VIEWS:
      rgb[v].append(chw(out["rgb"][v]))
      seg[v].append(lut[out["segm"][v]])
  obs = {}
  if "rgb" in modalities:
    obs["rgb"] = {v: np.stack(rgb[v]) for v in VIEWS}
  if "segm" in modalities:
    obs["segm"] = {v: np.stack(seg[v]) for v in VIEWS}
  obs["ee"] = np.asarray([int(lay.ee) for lay in layouts], np.int64)
  return obs
