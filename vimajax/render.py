"""Observation and prompt images: front/top RGB uint8 [128, 256, 3] + segmentation uint8 [128, 256].

Segmentation ids (vimajax/layout.py): plane 0, table 1, object slot i -> 3 + i, nothing 255. The arm
(geom group 4) and the collision boxes (group 3) are never drawn. Modes:
* "obs"    observation (spec 2.1, 9.1): plane, table, objects.
* "scene"  prompt scene image (spec 8.4): the same drawing (no robot), objects at the given poses.
* "object" prompt object image (spec 8.3): no plane/table, white background; build its layout with
           `object_layout`.
Two paths give the same images up to renderer differences:
* `CpuRenderer`: mujoco.Renderer (EGL/OSMesa) over one env at a time, that env's fields written
  into a host MjModel. Used by CI.
* `WarpRenderer`: MJX's MuJoCo-Warp batch ray tracer (`mjx.render_with_segmentation`) inside jit,
  NVIDIA GPU only (needs warp-lang and WorldConfig(impl="warp")).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from vimajax import gl_guard
from vimajax import layout as L
from vimajax import scene
from vimajax.world import World, WorldState

HEIGHT, WIDTH = 128, 256
CAMERAS = ("front", "top")
MODES = ("obs", "scene", "object")
OBJECT_PROMPT_POS = (0.5, 0.0)  # spec 8.3: object at (0.5, 0) with yaw pi/2
OBJECT_PROMPT_YAW = np.pi / 2
_OBJ_GEOM = int(mujoco.mjtObj.mjOBJ_GEOM)  # a plain int: comparing to the enum is per-element Python


class RenderError(ValueError):
  pass


def _check_mode(mode):
  if mode not in MODES:
    raise RenderError(f"unknown render mode {mode!r}; valid: {', '.join(MODES)}")


def object_layout(obj_type: int, size, texture: int, num_slots: int = L.MAX_OBJECTS) -> L.Layout:
  """Layout for a spec-8.3 object image: one object in slot 0 at (0.5, 0, size_z / 2), yaw pi/2."""
  lay = L.Layout.empty(num_slots)
  size = jnp.asarray(size, jnp.float32)
  pos = jnp.array([OBJECT_PROMPT_POS[0], OBJECT_PROMPT_POS[1], 0.0]).at[2].set(size[2] / 2)
  return lay.replace(obj_type=lay.obj_type.at[0].set(obj_type), size=lay.size.at[0].set(size),
                     texture=lay.texture.at[0].set(texture), pos=lay.pos.at[0].set(pos),
                     yaw=lay.yaw.at[0].set(OBJECT_PROMPT_YAW), active=lay.active.at[0].set(True))


def mode_fields(world: World, fields: dict, mode: str) -> dict:
  """Per-env fields adjusted for a render mode ("object": plane and table transparent)."""
  _check_mode(mode)
  if mode != "object":
    return fields
  ix = world.ix
  rgba = fields["geom_rgba"].at[jnp.array([ix.plane_geom, ix.table_geom]), 3].set(0.0)
  return dict(fields, geom_rgba=rgba)


def collapse_hidden(visual: jnp.ndarray, geom_body: jnp.ndarray, geom_rgba: jnp.ndarray, d):
  """Data for the ray cast only: every hidden (alpha 0) visual object geom becomes a point box
  at its body's origin (geom_xpos = body xpos, geom_xmat = 0, so its scene-BVH box, mesh bounds
  or box size rotated by xmat, has no extent). The cast skips alpha-0 geoms before it reads their
  pose, so frames are unchanged; what changes is the refit BVH: parked geoms no longer stretch
  the boxes of their shown slot-mates' ancestors up to their park height (docs/design.md 5d).
  Physics never sees this Data. visual: bool [ngeom]; geom_body: int [ngeom]; geom_rgba [ngeom, 4].
  """
  hidden = visual & (geom_rgba[:, 3] == 0)
  xpos = jnp.where(hidden[:, None], d.xpos[geom_body], d.geom_xpos)
  xmat = jnp.where(hidden[:, None, None], jnp.zeros_like(d.geom_xmat), d.geom_xmat)
  return d.replace(geom_xpos=xpos, geom_xmat=xmat)


def visual_object_geoms(world: World) -> np.ndarray:
  """bool [ngeom]: the slots' visual geoms (boxes and mesh variants)."""
  vis = np.zeros(world.m.ngeom, bool)
  vis[np.asarray(world.ix.mesh_geom).ravel()] = True
  vis[np.asarray(world.ix.vbox_geom).ravel()] = True
  return vis


def _white_background(rgb, seg):
  return np.where((seg == L.SEG_EMPTY)[..., None], np.uint8(255), rgb)


class CpuRenderer:
  """mujoco.Renderer over one env at a time. Not thread-safe; call close() when done."""

  def __init__(self, world: World, height: int = HEIGHT, width: int = WIDTH):
    import copy
    self.world = world
    self.m = copy.deepcopy(world.m)
    self.d = mujoco.MjData(self.m)
    self._r = gl_guard.new_renderer(self.m, height, width)
    self._opt = mujoco.MjvOption()
    self._opt.geomgroup[:] = 0
    self._opt.geomgroup[scene.GROUP_STATIC] = 1
    self._opt.geomgroup[scene.GROUP_OBJECT] = 1
    self._opt.sitegroup[:] = 0
    self._seg_lut = np.append(world.ix.geom_seg, np.uint8(L.SEG_EMPTY))  # index -1 -> 255
    self._fields = jax.jit(lambda lay: world.env_fields(lay))
    self._cam = {c: mujoco.mj_name2id(self.m, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in CAMERAS}
    scn = self._r.scene
    for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                 mujoco.mjtRndFlag.mjRND_SKYBOX, mujoco.mjtRndFlag.mjRND_FOG):
      scn.flags[flag] = 0

  def close(self):
    if self._r is not None:
      gl_guard.close(self._r)
      self._r = None

  def __enter__(self):
    return self

  def __exit__(self, *exc):
    self.close()

  def _write(self, layout: L.Layout, qpos: np.ndarray | None, mode: str):
    f = mode_fields(self.world, self._fields(layout), mode)
    for k, v in jax.device_get(f).items():
      getattr(self.m, k)[...] = np.asarray(v).reshape(getattr(self.m, k).shape)
    if qpos is None:  # objects at their layout poses (prompt images, no physics)
      qpos = np.asarray(jax.device_get(self.world.reset_qpos(layout)))
    self.d.qpos[:] = qpos
    mujoco.mj_kinematics(self.m, self.d)
    mujoco.mj_camlight(self.m, self.d)

  def render_one(self, layout: L.Layout, qpos: np.ndarray | None = None,
                 mode: str = "obs") -> dict:
    """One env (unbatched layout, qpos [nq] or None for the layout poses).

    Returns {"rgb": {"front", "top": uint8 [H, W, 3]}, "segm": {...: uint8 [H, W]}}.
    """
    self._write(layout, qpos, mode)
    out = {"rgb": {}, "segm": {}}
    for cam in CAMERAS:
      self._r.update_scene(self.d, self._cam[cam], self._opt)
      with gl_guard.rendering(self._r):
        self._r.disable_segmentation_rendering()
        rgb = self._r.render().copy()
        self._r.enable_segmentation_rendering()
        raw = self._r.render()
      ids = np.where(raw[..., 1] == _OBJ_GEOM, raw[..., 0], -1)
      seg = self._seg_lut[ids]
      if mode == "object":
        rgb = _white_background(rgb, seg)
      out["rgb"][cam], out["segm"][cam] = rgb, seg
    self._r.disable_segmentation_rendering()
    return out

  def render(self, states_or_layouts, mode: str = "obs") -> dict:
    """A batch: WorldState [N] (observation of the current poses) or Layout [N] (layout poses).

    Returns {"rgb": {cam: uint8 [N, H, W, 3]}, "segm": {cam: uint8 [N, H, W]}}.
    """
    _check_mode(mode)
    if isinstance(states_or_layouts, WorldState):
      lays = jax.device_get(states_or_layouts.layout)
      qpos = np.asarray(jax.device_get(states_or_layouts.data.qpos))
    else:
      lays, qpos = jax.device_get(states_or_layouts), None
    n = np.asarray(lays.obj_type).shape[0]
    outs = [self.render_one(jax.tree.map(lambda x: x[i], lays),
                            None if qpos is None else qpos[i], mode) for i in range(n)]
    return {k: {c: np.stack([o[k][c] for o in outs]) for c in CAMERAS} for k in ("rgb", "segm")}


class WarpRenderer:
  """Batch renderer on the GPU through MJX-Warp. `render(states)` is jittable.

  The render context fixes the number of worlds: `num_envs` must equal the batch size. Its
  buffers are freed when this object is: keep it alive until the frames it renders are ready
  (a temporary `jax.jit(WarpRenderer(...).render)(s)` fails with an FFI KeyError).
  """

  def __init__(self, world: World, num_envs: int, height: int = HEIGHT, width: int = WIDTH):
    if world.config.impl != "warp":
      raise RenderError("WarpRenderer needs World(WorldConfig(impl='warp'))")
    from mujoco import mjx
    self.world, self.num_envs = world, num_envs
    self.rc = mjx.create_render_context(
        world.m, nworld=num_envs, cam_res=(width, height), render_rgb=True, render_depth=False,
        render_seg=True, use_textures=True, use_shadows=False,
        enabled_geom_groups=[scene.GROUP_STATIC, scene.GROUP_OBJECT],
        cam_active=list(CAMERAS), background_color=(1.0, 1.0, 1.0, 1.0), enable_specular=False)
    self._lut = jnp.asarray(np.append(world.ix.geom_seg, np.uint8(L.SEG_EMPTY)))
    self._visual = jnp.asarray(visual_object_geoms(world))
    self._geom_body = jnp.asarray(world.m.geom_bodyid)
    # The context lists the active cameras in the order cam_active names them.
    self._cam_index = {c: i for i, c in enumerate(CAMERAS)}

  def render(self, states: WorldState, mode: str = "obs") -> dict:
    """Batched states [num_envs] -> same dict as CpuRenderer.render, as jax arrays."""
    from mujoco import mjx
    _check_mode(mode)
    w, rc = self.world, self.rc.pytree()

    def one(s):  # per env, so only the swapped-in fields are batched (not meshes/textures)
      f = mode_fields(w, w.env_fields(s.layout, s.held_rel), mode)
      mx = w.mx.replace(**f)
      d = collapse_hidden(self._visual, self._geom_body, f["geom_rgba"], s.data)
      d = mjx.refit_bvh(mx, d, rc)
      rgb, _, seg, _ = mjx.render_with_segmentation(mx, d, rc)
      return rgb, seg

    rgb, seg = jax.vmap(one)(states)
    out = {"rgb": {}, "segm": {}}
    for cam in CAMERAS:
      k = self._cam_index[cam]
      img = jnp.round(mjx.get_rgb(rc, k, rgb) * 255.0).astype(jnp.uint8)
      ids = mjx.get_segmentation(rc, k, seg)
      sg = self._lut[jnp.where(ids < 0, -1, ids)]
      if mode == "object":
        img = jnp.where((sg == L.SEG_EMPTY)[..., None], jnp.uint8(255), img)
      out["rgb"][cam], out["segm"][cam] = img, sg
    return out
