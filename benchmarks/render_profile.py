"""Where a Warp frame's time goes (`python -m benchmarks.world --render warp --render-profile`).

Two groups of variants, each one row of ms per batch and frames/s in benchmarks/results.csv:

* Cost split: BVH refit alone; the ray cast with RGB + seg, RGB only, untextured, face normals,
  fewer lighting terms; the full `WarpRenderer.render` (cast + unpacking to uint8 / slot ids).
* BVH layout. MuJoCo-Warp builds each world's scene BVH once, when the render context is made,
  from the model's default pose, and afterwards only refits it. Every slot carries one visual geom
  per mesh variant (62) and per visual box (5); the hidden ones are parked PARK_Z + 1 m * j above
  their body. So the tree's topology groups leaves by parking height, and an active geom's
  ancestors stretch from the table to 50-600 m up. (One mesh geom per slot with a per-env mesh id
  would be the cure, but `geom_dataid` is static metadata of mjx.Model and cannot be batched from
  JAX.) The variants:
  - "hidden visuals at rest": hidden visual geoms stay at their body (alpha 0, which the ray
    cast skips) instead of parked, in the frames and in the pose the BVH is built from;
  - "BVH built from env 0": the context is built from a model whose default pose and per-env
    fields are env 0's, so the topology is that of a real scene;
  - "active geoms only": all envs show env 0's scene and the hidden geoms are left out of the
    BVH (an upper bound; the baseline for it is the plain cast on the same replicated states).
  Each variant's frames are checked against the plain cast: `mismatch_px` (RGB or seg differs) is
  printed and stored in the row's config, so a faster variant that draws something else shows.
  These casts use the hidden geoms as simulated (the layout before `render.collapse_hidden`);
  "full render" is WarpRenderer, which collapses them. ("hidden visuals at rest" moves geom_pos
  only, which the refit does not read: it reads Data.geom_xpos. At run time its geoms are still
  parked; only the build pose differs.)
* Layout of the hidden geoms (`layout_variants`, rows "render_layout_ms", interleaved rounds,
  median wall ms and process CPU ms): the same cast with the hidden geoms' render-time pose
  overridden ("pt_body" = `render.collapse_hidden`: point boxes at the body origin) and/or the
  BVH built from another pose; each checked for identical frames against the plain cast.
  `benchmarks/render_layout_cpu.py` runs them on the CPU.
"""
from __future__ import annotations

import copy
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import results
from benchmarks.timing import timed
from vimajax.world import World

HIDDEN_GROUP = 5  # a geom group the render context does not enable


def _write_env(m, fields: dict, qpos) -> None:
  """Write one env's (unbatched) fields and pose into host MjModel `m` (as its defaults)."""
  for k, v in jax.device_get(fields).items():
    getattr(m, k)[...] = np.asarray(v).reshape(getattr(m, k).shape)
  m.qpos0[:] = np.asarray(qpos)


def _visual_geoms(world: World) -> tuple[np.ndarray, np.ndarray]:
  """(bool [ngeom] visual object geoms, float [ngeom, 3] their pose at the body when shown)."""
  ix, ng = world.ix, world.m.ngeom
  mg, vg = np.asarray(ix.mesh_geom).ravel(), np.asarray(ix.vbox_geom).ravel()
  vis = np.zeros(ng, bool)
  vis[mg] = vis[vg] = True
  rest = np.zeros((ng, 3), np.float32)
  rest[mg] = np.asarray(world.m.geom_pos[mg] - ix.park_pos[mg])
  return vis, rest


def _context(w: World, num_envs: int, mjm=None, **kw):
  """The render context WarpRenderer uses (front + top, RGB + seg), from `mjm` (default: the
  world's model) and with `kw` overriding its settings."""
  from mujoco import mjx
  from vimajax import render as R
  base = dict(cam_res=(R.WIDTH, R.HEIGHT), render_rgb=True, render_depth=False, render_seg=True,
              use_textures=True, use_shadows=False, cam_active=list(R.CAMERAS),
              enabled_geom_groups=[R.scene.GROUP_STATIC, R.scene.GROUP_OBJECT],
              background_color=(1.0, 1.0, 1.0, 1.0), enable_specular=False)
  return mjx.create_render_context(w.m if mjm is None else mjm, nworld=num_envs, **(base | kw))


def _env0_and_replicated(state, num_envs: int):
  """(env 0's unbatched state, the batch with env 0 in every env)."""
  batched = lambda x: x.ndim > 0 and x.shape[0] == num_envs
  s0 = jax.tree.map(lambda x: x[0] if batched(x) else x, state)
  replicated = jax.tree.map(lambda x: jnp.broadcast_to(x[:1], x.shape) if batched(x) else x, state)
  return s0, replicated


def profile_render(world: World, state, num_envs: int, reps: int, cfg: dict):
  """Times every variant at `num_envs` (= the batch of `state`) and appends a row each."""
  from mujoco import mjx
  from vimajax import render as R
  w = world
  wr = R.WarpRenderer(world, num_envs)
  vis, rest = _visual_geoms(w)
  vis_j, rest_j = jnp.asarray(vis), jnp.asarray(rest)

  ctx = lambda mjm=None, **kw: _context(w, num_envs, mjm, **kw)

  def fields(s, unpark=False):
    f = R.mode_fields(w, w.env_fields(s.layout, s.held_rel), "obs")
    if unpark:  # hidden visual geoms at their body instead of parked
      hidden = vis_j & (f["geom_rgba"][:, 3] == 0)
      f = dict(f, geom_pos=jnp.where(hidden[:, None], rest_j, f["geom_pos"]))
    return f

  def refit_only(rc):
    return lambda st: jax.vmap(
        lambda s: mjx.refit_bvh(w.mx.replace(**fields(s)), s.data, rc.pytree()).qpos)(st)

  def cast(rc, seg: bool = True, unpark: bool = False):
    def one(s):
      mx = w.mx.replace(**fields(s, unpark))
      d = mjx.refit_bvh(mx, s.data, rc.pytree())
      if seg:
        rgb, _, sg, _ = mjx.render_with_segmentation(mx, d, rc.pytree())
        return rgb, sg
      return mjx.render(mx, d, rc.pytree())[0], None
    return lambda st: jax.vmap(one)(st)

  # Models the BVH-layout contexts are built from.
  s0, replicated = _env0_and_replicated(state, num_envs)
  f0 = jax.device_get(fields(s0))
  m_rest = copy.deepcopy(w.m)
  m_rest.geom_pos[vis] = rest[vis]
  m_env0 = copy.deepcopy(w.m)
  _write_env(m_env0, f0, s0.data.qpos)
  m_lean = copy.deepcopy(m_env0)
  m_lean.geom_group[vis & (np.asarray(f0["geom_rgba"])[:, 3] == 0)] = HIDDEN_GROUP

  rc_full = ctx()
  rcs = dict(rgb=ctx(render_seg=False), flat=ctx(use_textures=False),
             facet=ctx(enable_vertex_normals=False),  # flat shading: no normal interpolation
             light=ctx(enable_emission=False, enable_per_light_ambient=False),
             rest=ctx(m_rest), env0=ctx(m_env0), lean=ctx(m_lean))
  # name -> (fn, states, reference name or None); the reference draws the same frames.
  variants = {
      "refit_bvh only": (refit_only(rc_full), state, None),
      "cast rgb+seg": (cast(rc_full), state, None),
      "cast rgb only": (cast(rcs["rgb"], seg=False), state, None),
      "cast rgb+seg untextured": (cast(rcs["flat"]), state, None),
      "cast rgb+seg face normals": (cast(rcs["facet"]), state, None),
      "cast rgb+seg no emission/per-light ambient": (cast(rcs["light"]), state, None),
      "cast rgb+seg hidden visuals at rest": (cast(rcs["rest"], unpark=True), state,
                                              "cast rgb+seg"),
      "cast rgb+seg BVH built from env 0": (cast(rcs["env0"]), state, "cast rgb+seg"),
      "cast rgb+seg env 0 everywhere": (cast(rc_full), replicated, None),
      "cast rgb+seg env 0 everywhere, active geoms only": (cast(rcs["lean"]), replicated,
                                                           "cast rgb+seg env 0 everywhere"),
      "full render (cast + unpack)": (wr.render, state, None),
  }
  frames = {}
  for name, (fn, st, ref) in variants.items():
    out, _, dt = timed(jax.jit(fn), st, reps=reps)
    c = dict(cfg, variant=name)
    if name.startswith("cast rgb+seg") and out[1] is not None:
      frames[name] = (np.asarray(out[0]), np.asarray(out[1]))
    if ref is not None:
      (a_rgb, a_seg), (b_rgb, b_seg) = frames[name], frames[ref]
      px = (a_rgb != b_rgb) | (a_seg != b_seg).any(-1)
      c["mismatch_px"] = int(px.sum())
      print(f"  {name}: {c['mismatch_px']} of {px.size} pixels differ from {ref!r}")
    print(f"  {name}: {dt * 1e3:.2f} ms/batch, {num_envs / dt:.0f} frames/s")
    results.append("world", "render_profile_ms", dt * 1e3, "ms", backend="warp",
                   num_envs=num_envs, config=c)
    results.append("world", "render_profile_frames_per_s", num_envs / dt, "frames/s",
                   backend="warp", num_envs=num_envs, config=c)
    del out
  del rc_full, rcs, wr, frames
  layout_variants(w, state, num_envs, reps, LAYOUT_GPU, cfg)


# ------------------------------------------------------------------ layout of the hidden geoms
def _park_override(w: World, how: str):
  """Render-time placement of the hidden visual geoms: (fields, data) -> data. "keep": as
  simulated (parked PARK_Z + 1 m * j above the body); "pt_body": `render.collapse_hidden` (point
  boxes at the body origin: what WarpRenderer does); "pt_park": point boxes where parked;
  "below": full boxes 1 m under the floor at the body's xy."""
  from vimajax import render as R
  vis, body = jnp.asarray(R.visual_object_geoms(w)), jnp.asarray(w.m.geom_bodyid)
  if how not in ("keep", "pt_body", "pt_park", "below"):
    raise ValueError(f"unknown park override {how!r}")

  def f(fields, d):
    if how == "keep":
      return d
    if how == "pt_body":
      return R.collapse_hidden(vis, body, fields["geom_rgba"], d)
    hidden = vis & (fields["geom_rgba"][:, 3] == 0)
    if how == "pt_park":
      return d.replace(geom_xmat=jnp.where(hidden[:, None, None], 0.0, d.geom_xmat))
    tgt = d.xpos[body] * jnp.array([1.0, 1.0, 0.0]) - jnp.array([0.0, 0.0, 1.0])
    return d.replace(geom_xpos=jnp.where(hidden[:, None], tgt, d.geom_xpos))
  return f


LAYOUT_GPU = ("lean env0 everywhere", "pt_body env0 everywhere", "pt_body",
              "pt_body / BVH park@table", "pt_park")


def layout_variants(w: World, state, num_envs: int, reps: int, names=None, cfg=None):
  """Times the ray cast (refit + RGB + seg) per hidden-geom layout; frames vs the plain cast.

  Returns {variant: ms per batch}. Each row also goes to benchmarks/results.csv when `cfg` is set.
  """
  from mujoco import mjx
  from vimajax import render as R

  ctx = lambda mjm: _context(w, num_envs, mjm)

  def cast(rc, how="keep"):
    park = _park_override(w, how)

    def one(s):
      fl = R.mode_fields(w, w.env_fields(s.layout, s.held_rel), "obs")
      mx = w.mx.replace(**fl)
      d = park(fl, s.data)
      d = mjx.refit_bvh(mx, d, rc.pytree())
      rgb, _, sg, _ = mjx.render_with_segmentation(mx, d, rc.pytree())
      return rgb, sg
    return lambda st: jax.vmap(one)(st)

  vis, rest = _visual_geoms(w)
  s0, replicated = _env0_and_replicated(state, num_envs)
  f0 = jax.device_get(R.mode_fields(w, w.env_fields(s0.layout, s0.held_rel), "obs"))
  models = {}

  def model(key):
    if key not in models:
      if key == "default":
        models[key] = w.m
      elif key == "lean":
        m = copy.deepcopy(w.m)
        _write_env(m, f0, s0.data.qpos)
        m.geom_group[vis & (np.asarray(f0["geom_rgba"])[:, 3] == 0)] = HIDDEN_GROUP
        models[key] = m
      elif key in ("rest@home", "rest@table", "park@table"):
        m = copy.deepcopy(w.m)
        if key != "park@table":
          m.geom_pos[vis] = rest[vis]  # every visual geom at its body (vboxes at the centre)
        if key != "rest@home":  # slot bodies on a 2 x 4 grid over the workspace
          ix = w.ix
          for i in range(ix.num_slots):
            m.qpos0[ix.slot_qpos[i]] = [0.3 + 0.4 * (i % 2), -0.375 + 0.25 * (i // 2 % 4), 0.05,
                                        1, 0, 0, 0]
        models[key] = m
      else:
        raise ValueError(key)
    return models[key]

  # name -> (context model, park, replicated states?, reference)
  table = {
      "plain": ("default", "keep", False, None),
      "plain env0 everywhere": ("default", "keep", True, None),
      "lean env0 everywhere": ("lean", "keep", True, "plain env0 everywhere"),
      "pt_park": ("default", "pt_park", False, "plain"),
      "pt_body": ("default", "pt_body", False, "plain"),
      "below": ("default", "below", False, "plain"),
      "pt_body env0 everywhere": ("default", "pt_body", True, "plain env0 everywhere"),
      "pt_body / BVH rest@home": ("rest@home", "pt_body", False, "plain"),
      "pt_body / BVH rest@table": ("rest@table", "pt_body", False, "plain"),
      "pt_body / BVH park@table": ("park@table", "pt_body", False, "plain"),
      "plain / BVH rest@table": ("rest@table", "keep", False, "plain"),
  }
  names = list(table) if names is None else names
  mismatch = {}
  for n in names:
    if n not in table:
      raise ValueError(f"unknown layout variant {n!r}; valid: {', '.join(table)}")
  order = []  # references before the variants compared with them
  for n in names:
    ref = table[n][3]
    order += [x for x in (ref, n) if x is not None and x not in order]
  frames, fns, rcs = {}, {}, {}
  for name in order:  # compile, first frames, mismatch vs reference
    mkey, how, rep, ref = table[name]
    rcs.setdefault(mkey, ctx(model(mkey)))
    fn, st = jax.jit(cast(rcs[mkey], how)), (replicated if rep else state)
    o, first, _ = timed(fn, st, reps=0)
    frames[name] = (np.asarray(o[0]), np.asarray(o[1]))
    fns[name] = (fn, st)
    if ref is not None:
      (a_rgb, a_seg), (b_rgb, b_seg) = frames[name], frames[ref]
      px = (a_rgb != b_rgb) | (a_seg != b_seg).any(-1)
      mismatch[name] = int(px.sum())
      print(f"  {name}: {mismatch[name]} of {px.size} px differ from {ref!r}", flush=True)
  # Interleaved rounds (the machine may be shared): each round times every variant once.
  wall = {n: [] for n in order}
  cpu = {n: [] for n in order}
  for _ in range(reps):
    for name in order:
      fn, st = fns[name]
      c = time.process_time()
      _, _, dt = timed(fn, st, reps=1)
      wall[name].append(dt * 1e3)
      cpu[name].append((time.process_time() - c) * 1e3 / 2)  # timed makes 2 calls
  out = {}
  for name in order:
    out[name] = (float(np.median(wall[name])), float(np.median(cpu[name])))
    print(f"  {name}: median {out[name][0]:.1f} ms/batch wall, {out[name][1]:.1f} ms CPU "
          f"(wall min {min(wall[name]):.1f}, {reps} rounds)", flush=True)
    if cfg is not None:
      c = dict(cfg, variant="layout " + name, cpu_ms=out[name][1])
      if name in mismatch:
        c["mismatch_px"] = mismatch[name]
      results.append("world", "render_layout_ms", out[name][0], "ms", backend="warp",
                     num_envs=num_envs, config=c)
  return out
