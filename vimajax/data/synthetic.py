"""A SYNTHETIC episode source for testing the dataset machinery (not a simulator).

`SyntheticSource` draws correctly shaped, deterministic episodes from (seed, task, partition,
attempt): coloured boxes on the table background in both views, each action moving one object from
pose0 to pose1 (the pixels follow the actions through the top/front pixel maps of vima-bench §2.2),
prompts that use the task's placeholder names of vima-bench §8.1, object assets on white and scene
assets of the start frame. About 20% of attempts fail, to exercise the discard path. Nothing here
is physically meaningful; the real source is the jitted mixed-task rollout (issue 4).
"""
from __future__ import annotations

import dataclasses

import numpy as np

from vimajax.data import schema
from vimajax.layout import SEG_EMPTY, SEG_FIRST_OBJECT, SEG_PLANE, SEG_TABLE, SPATULA, SUCTION

# vima-bench §8.1: image placeholders per task (object / scene), repeats included (task 16).
_PLACEHOLDERS = {
    "visual_manipulation": ["dragged_obj_1", "base_obj"],
    "scene_understanding": ["scene"],
    "rotate": ["dragged_obj"],
    "rearrange": ["scene"],
    "rearrange_then_restore": ["scene"],
    "novel_adj": [f"demo_blicker_obj_{i}" for i in (1, 2, 3)]
                 + [f"demo_less_blicker_obj_{i}" for i in (1, 2, 3)] + ["dragged_obj", "base_obj"],
    "novel_noun": ["dragged_obj_1", "base_obj"],
    "twist": [f"before_twist_{i}" for i in (1, 2, 3)] + [f"after_twist_{i}" for i in (1, 2, 3)],
    "follow_motion": ["dragged_obj", "frame_0", "frame_1", "frame_2"],
    "follow_order": ["frame_0", "frame_1", "frame_2"],
    "sweep_without_exceeding": ["swept_obj", "bounds", "constraint"],
    "sweep_without_touching": ["swept_obj", "bounds", "constraint"],
    "same_texture": ["base_obj"],
    "same_shape": ["base_obj"],
    "manipulate_old_neighbor": ["dragged_obj", "base_obj", "base_obj"],
    "pick_in_order_then_restore": ["dragged_obj", "base_obj_1", "base_obj_2"],
}
_PLACEHOLDERS["novel_adj_and_noun"] = _PLACEHOLDERS["novel_adj"]
_SCENE_PREFIXES = ("scene", "before_twist", "after_twist", "frame_", "start_scene", "end_scene")
FAIL_RATE = 0.2


def _to_top(xy):
  """World (x, y) -> top-view (row, col) pixels (vima-bench §2.2)."""
  return 64 + 250.98 * (xy[..., 0] - 0.5), 128 + 250.98 * xy[..., 1]


def _to_front(xy):
  """World (x, y) at z = 0 -> front-view (row, col)."""
  return 64 + 177.78 * (xy[..., 0] - 0.41), 128 + 251.41 * xy[..., 1]


def _draw(cfg, centers, half, colors, ids, visible, scene_bg=True):
  """rgb [2, H, W, 3], seg [2, H, W] with boxes; centers [N, 2] world xy, half [N, 2] pixels."""
  H, W = cfg.height, cfg.width
  rgb = np.full((2, H, W, 3), 255 if not scene_bg else 239, np.uint8)
  seg = np.full((2, H, W), SEG_EMPTY if not scene_bg else SEG_PLANE, np.uint8)
  if scene_bg:
    rgb[1], seg[1] = 47, SEG_TABLE
    rgb[0, 36:], seg[0, 36:] = 47, SEG_TABLE
  for v, proj, squash in ((0, _to_front, 0.7), (1, _to_top, 1.0)):
    r, c = proj(centers)
    for i in np.flatnonzero(visible):
      hr, hc = max(1, int(half[i, 0] * squash)), int(half[i, 1])
      r0, r1 = int(np.clip(r[i] - hr, 0, H)), int(np.clip(r[i] + hr + 1, 0, H))
      c0, c1 = int(np.clip(c[i] - hc, 0, W)), int(np.clip(c[i] + hc + 1, 0, W))
      rgb[v, r0:r1, c0:c1] = colors[i]
      seg[v, r0:r1, c0:c1] = ids[i]
  return rgb, seg


class SyntheticSource(schema.EpisodeSource):
  """Deterministic fake episodes with the exact stored shapes (a test source, see module doc)."""
  name = "synthetic"
  synthetic = True

  def generate(self, requests):
    eps = [self._one(r) for r in requests]
    out = {k: np.stack([e[k] for e in eps]) for k in schema.SOURCE_FIELDS}
    out["prompt"] = [e["prompt"] for e in eps]
    return out

  def _one(self, req: schema.EpisodeRequest) -> dict:
    cfg, specs = self.cfg, schema.field_specs(dataclasses.replace(self.cfg, store_rgb=True))
    rng = np.random.default_rng(req.key_ints())
    S = cfg.max_objects
    ep = {k: np.zeros(specs[k].shape, specs[k].dtype) for k in schema.SOURCE_FIELDS}
    n_obj = int(rng.integers(2, S + 1))
    active = np.arange(S) < n_obj
    ep["obj_active"] = active
    ep["obj_type"][:n_obj] = rng.integers(0, 29, n_obj)
    ep["obj_texture"][:n_obj] = rng.integers(0, 80, n_obj)
    ep["obj_size"][:n_obj] = rng.uniform(0.03, 0.12, (n_obj, 3))
    ep["obj_fixed"][:n_obj] = np.arange(n_obj) == 0
    sweep = req.task.startswith("sweep")
    ep["ee"] = SPATULA if sweep else SUCTION
    colors = rng.integers(0, 256, (S, 3)).astype(np.uint8)
    half = rng.integers(2, 9, (S, 2))
    ids = SEG_FIRST_OBJECT + np.arange(S)
    pos = np.stack([rng.uniform(0.3, 0.7, S), rng.uniform(-0.45, 0.45, S)], axis=1)
    pos[~active] = 0.5

    steps = int(rng.integers(1, min(schema.ORACLE_MAX_STEPS[req.task], cfg.t_max) + 1))
    success = bool(rng.random() >= FAIL_RATE)
    ep["num_steps"], ep["success"] = steps, success
    frames = [_draw(cfg, pos, half, colors, ids, active)]
    for t in range(steps):
      i = int(rng.integers(0, n_obj))
      target = np.array([rng.uniform(0.3, 0.7), rng.uniform(-0.45, 0.45)])
      yaw0, yaw1 = rng.uniform(-np.pi, np.pi, 2)
      ep["pose0_position"][t], ep["pose1_position"][t] = pos[i], target
      ep["pose0_rotation"][t] = (0, 0, np.sin(yaw0 / 2), np.cos(yaw0 / 2))
      ep["pose1_rotation"][t] = (0, 0, np.sin(yaw1 / 2), np.cos(yaw1 / 2))
      pos[i] = target
      frames.append(_draw(cfg, pos, half, colors, ids, active))
    ep["step_success"][steps - 1] = success
    ep["step_failure"][steps - 1] = not success
    ep["rgb"][:steps + 1] = np.stack([f[0] for f in frames])
    ep["seg"][:steps + 1] = np.stack([f[1] for f in frames])

    names = list(dict.fromkeys(_PLACEHOLDERS[req.task]))
    ep["asset_name"][:], ep["asset_type"][:], ep["asset_obj_ids"][:] = -1, schema.ASSET_NONE, -1
    for a, name in enumerate(names):
      ep["asset_name"][a] = schema.placeholder_id(name)
      if name.startswith(_SCENE_PREFIXES):
        ep["asset_type"][a] = schema.ASSET_SCENE
        ep["asset_rgb"][a], ep["asset_seg"][a] = frames[0]
        ep["asset_obj_ids"][a, :n_obj] = ids[:n_obj]
      else:
        ep["asset_type"][a] = schema.ASSET_OBJECT
        i = int(rng.integers(0, n_obj))
        one = np.arange(S) == i
        center = np.tile([[0.5, 0.0]], (S, 1))
        ep["asset_rgb"][a], ep["asset_seg"][a] = _draw(cfg, center, half * 2, colors, ids, one, False)
        ep["asset_obj_ids"][a, 0] = ids[i]
    words = ["{" + n + "}" for n in _PLACEHOLDERS[req.task]]
    ep["prompt"] = (f"Synthetic {req.task} episode {req.attempt}: use " + ", then ".join(words)
                    + " (not a simulation).")
    return ep

