"""What a learned policy sees: observation images (every step, inside the rollout) and the prompt
images (once, on the host before the rollout; `vimajax.policy.build_prompts` assembles them).

* `CpuObserver`: `vimajax.render.CpuRenderer` through `jax.pure_callback` (CPU tests).
* `ItemsObserver`: prompt images in one batched render (`vimajax.sim_render.WarpItems` / CpuItems).
* `WarpObserver`: the MJX-Warp ray tracer inside the rollout (GPU, with PhysicsExecutor).
Moved out of `vimajax.policy`, which re-exports every name.
"""
from __future__ import annotations

import jax
import numpy as np
import jax.numpy as jnp


# ------------------------------------------------------------------------------------------------
# What a learned policy sees: observation images (every step, inside the rollout) and the prompt
# (once, on the host before the rollout). Objects follow the training data (vimajax.data.objects):
# per view, slots in segmentation-id order (slot i -> id 3 + i), visible objects first.

IMAGE_FIELDS = ("crops", "bbox", "obj_mask", "rgb")
VIEWS = ("front", "top")  # models.obj_encoder.VIEWS order


def images_like(obs_slots: int, objects: bool, frames: bool, hw=(128, 256)):
  """models.Images of zeros for one env's observation: crops [2, N, 3, 32, 32], bbox [2, N, 4],
  obj_mask [2, N] (objects) and rgb [2, 3, H, W] (frames); unused fields None."""
  from models.vima import Images
  n, (h, w) = obs_slots, hw
  return Images(crops=jnp.zeros((2, n, 3, 32, 32), jnp.uint8) if objects else None,
                bbox=jnp.zeros((2, n, 4), jnp.int32) if objects else None,
                obj_mask=jnp.zeros((2, n), bool) if objects else None,
                rgb=jnp.zeros((2, 3, h, w), jnp.uint8) if frames else None)


def _views_to_images(out: dict, n_slots: int, objects: bool, frames: bool, ids) -> dict:
  """Host: render dict {"rgb": {cam: HWC}, "segm": {cam: HW}} -> numpy Images fields [V, ...],
  objects cut by the training data's rule (vimajax.data.objects.object_view)."""
  from vimajax.data.objects import object_view
  res = {}
  if objects:
    parts = [object_view(out["rgb"][v], out["segm"][v], np.asarray(ids), n_slots) for v in VIEWS]
    res["crops"] = np.stack([np.moveaxis(p["crop"], -1, -3) for p in parts])
    res["bbox"] = np.stack([p["bbox"] for p in parts]).astype(np.int32)
    res["obj_mask"] = np.stack([p["mask"] for p in parts])
  if frames:
    res["rgb"] = np.stack([np.moveaxis(out["rgb"][v], -1, 0) for v in VIEWS])
  return res


class CpuObserver:
  """Observation images from `vimajax.render.CpuRenderer` through `jax.pure_callback` (one host
  render per env and step: a host round trip, so CPU tests only; the GPU path is WarpObserver).

  world: vimajax.world.World; obs_slots: object slots per view (>= MAX_OBJECTS); objects /
  frames: which Images fields to fill (VIMA-style models / image baselines). The renderer's GL
  context lives on one private thread: every render (callbacks run on XLA's threads, prompts on
  the caller's) is handed to it. Call close() when done.
  """

  def __init__(self, world, obs_slots: int = 8, objects: bool = True, frames: bool = False,
               height: int = 128, width: int = 256):
    import concurrent.futures
    from vimajax.layout import MAX_OBJECTS, SEG_FIRST_OBJECT
    from vimajax.render import CpuRenderer
    if obs_slots < MAX_OBJECTS:
      raise ValueError(f"obs_slots={obs_slots} < MAX_OBJECTS={MAX_OBJECTS}")
    self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="cpu-observer")
    self.renderer = self._pool.submit(CpuRenderer, world, height, width).result()
    self.world, self.obs_slots = world, obs_slots
    self.objects, self.frames, self.hw = objects, frames, (height, width)
    self.ids = [SEG_FIRST_OBJECT + i for i in range(MAX_OBJECTS)]

  def like(self):
    """models.Images of zeros with one env's observation shapes."""
    return images_like(self.obs_slots, self.objects, self.frames, self.hw)

  def close(self):
    self._pool.submit(self.renderer.close).result()
    self._pool.shutdown()

  def host_images(self, layout, qpos, mode: str = "obs", n_slots: int | None = None) -> dict:
    """Host: numpy Images fields [V, ...] of one layout (qpos None: the layout's poses)."""
    out = self._pool.submit(self.renderer.render_one, layout, qpos, mode).result()
    return _views_to_images(out, n_slots or self.obs_slots, self.objects, self.frames, self.ids)

  def batch_images(self, reqs) -> list[dict]:
    """Host: [(layout, mode, n_slots)] -> numpy Images fields [V, ...] per request (layout poses)."""
    return [self.host_images(lay, None, mode, n) for lay, mode, n in reqs]

  def qpos(self, episode, pos, quat):
    """Traced: the world qpos with active slots at the given poses (others parked)."""
    w, lay = self.world, episode.layout
    hold = w.slot_hold_pose(lay)
    slots = jnp.where(lay.active[:, None], jnp.concatenate([pos, quat], -1), hold)
    return w.reset_qpos(lay).at[jnp.asarray(w.ix.slot_qpos)].set(slots)

  def __call__(self, episode, pos, quat, es=None):
    from models.vima import Images
    like = self.like()
    fields = [k for k in IMAGE_FIELDS if getattr(like, k) is not None]
    shapes = tuple(jax.ShapeDtypeStruct(getattr(like, k).shape, getattr(like, k).dtype)
                   for k in fields)

    def host(layout, qpos):
      f = self.host_images(jax.tree.map(np.asarray, layout), np.asarray(qpos))
      return tuple(np.asarray(f[k], s.dtype) for k, s in zip(fields, shapes))

    out = jax.pure_callback(host, shapes, episode.layout, self.qpos(episode, pos, quat),
                            vmap_method="sequential")
    return Images(**dict(zip(fields, out)))


class ItemsObserver:
  """Prompt images in ONE batched render (`vimajax.sim_render.WarpItems` on the GPU, or CpuItems):
  `batch_images` as CpuObserver's, object views from the device when the renderer cuts them."""

  def __init__(self, items, objects: bool = True, frames: bool = False):
    from vimajax.layout import MAX_OBJECTS, SEG_FIRST_OBJECT
    self.items, self.objects, self.frames = items, objects, frames
    self.ids = np.asarray([SEG_FIRST_OBJECT + i for i in range(MAX_OBJECTS)], np.int32)

  def batch_images(self, reqs) -> list[dict]:
    if not reqs:
      return []
    need = self.frames or not self.items.device_views
    out = self.items.render([(lay, None, mode, self.ids) for lay, mode, _ in reqs],
                            [need] * len(reqs))
    res = []
    for i, (_, _, n) in enumerate(reqs):
      rgb = out["rgb"][out["rgb_row"][i]] if need else None  # [V, H, W, 3]
      if self.items.device_views:
        f = {}
        if self.objects:
          pad = lambda x, fill=0: np.concatenate(
              [x, np.full((x.shape[0], n - x.shape[1]) + x.shape[2:], fill, x.dtype)], 1)
          f["crops"] = np.moveaxis(pad(out["crop"][i]), -1, -3)
          f["bbox"] = pad(out["bbox"][i]).astype(np.int32)
          f["obj_mask"] = pad(out["mask"][i], False)
        if self.frames:
          f["rgb"] = np.moveaxis(rgb, -1, 1)
      else:
        views = {"rgb": {v: rgb[k] for k, v in enumerate(VIEWS)},
                 "segm": {v: out["seg"][i][k] for k, v in enumerate(VIEWS)}}
        f = _views_to_images(views, n, self.objects, self.frames, self.ids)
      res.append(f)
    return res


class WarpObserver:
  """GPU: the MJX-Warp ray tracer inside the rollout (needs PhysicsExecutor: `es` is the
  WorldState). Per env, as `vimajax.render.WarpRenderer.render` does under its vmap."""

  def __init__(self, renderer, obs_slots: int = 8, objects: bool = True, frames: bool = False):
    self.r, self.obs_slots, self.objects, self.frames = renderer, obs_slots, objects, frames

  def like(self):
    return images_like(self.obs_slots, self.objects, self.frames, (128, 256))

  def __call__(self, episode, pos, quat, es=None):
    from mujoco import mjx
    from vimajax.data.objects import object_view_jax
    from models.vima import Images
    from vimajax import render as rd
    from vimajax.layout import MAX_OBJECTS, SEG_FIRST_OBJECT
    w, rc = self.r.world, self.r.rc.pytree()
    mx = w.mx.replace(**rd.mode_fields(w, w.env_fields(es.layout, es.held_rel), "obs"))
    d = mjx.refit_bvh(mx, es.data, rc)
    rgb, _, seg, _ = mjx.render_with_segmentation(mx, d, rc)
    ids = jnp.arange(MAX_OBJECTS) + SEG_FIRST_OBJECT
    crops, boxes, masks, frames = [], [], [], []
    for cam in rd.CAMERAS:
      k = self.r._cam_index[cam]
      img = jnp.round(mjx.get_rgb(rc, k, rgb) * 255.0).astype(jnp.uint8)
      sid = mjx.get_segmentation(rc, k, seg)
      sg = self.r._lut[jnp.where(sid < 0, -1, sid)]
      chw = jnp.moveaxis(img, -1, 0)
      v = object_view_jax(img, sg, ids, self.obs_slots)
      crops.append(jnp.moveaxis(v["crop"], -1, -3)), boxes.append(v["bbox"].astype(jnp.int32))
      masks.append(v["mask"]), frames.append(chw)
    st = lambda x: jnp.stack(x)
    return Images(crops=st(crops) if self.objects else None, bbox=st(boxes) if self.objects else None,
                  obj_mask=st(masks) if self.objects else None,
                  rgb=st(frames) if self.frames else None)
