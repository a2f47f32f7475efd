"""The per-env model fields of `vimajax.world.World`, in its base class `WorldFields`: the static
tables read from the shared model at construction (with the geom -> contact entity table that
`World.contacts` reads), `env_fields(layout)` (the geom, body and weld fields of ONE env, computed
inside jit) and `host_model` (those fields written into a MuJoCo C model). A subclass provides `m`
(mujoco.MjModel), `ix` (scene indices) and `mx` (mjx.Model) and calls `_build_tables()` once they
are set."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from vimajax import layout as L
from vimajax import scene


class WorldFields:
  """Per-env model fields of a `World` (a base class: uses the subclass's m, ix and mx)."""

  # ---------------------------------------------------------------------------- static tables
  def _build_tables(self):
    m, ix = self.m, self.ix
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    self._geom_pos0, self._geom_quat0 = f32(m.geom_pos), f32(m.geom_quat)
    self._geom_size0, self._geom_rgba0 = f32(m.geom_size), f32(m.geom_rgba)
    self._geom_rbound0 = f32(m.geom_rbound)
    self._geom_aabb0 = f32(np.asarray(m.geom_aabb).reshape(m.ngeom, 6))  # (centre, half size)
    self._geom_friction0, self._geom_matid0 = f32(m.geom_friction), jnp.asarray(m.geom_matid)
    self._body_mass0, self._eq_data0 = f32(m.body_mass), f32(m.eq_data)
    self._park = f32(ix.park_pos)
    # Rest pose of each mesh geom relative to its body (MuJoCo moved the mesh frame to its
    # inertial frame at compile time and folded the offset into geom_pos/quat).
    self._mesh_rest_pos = f32(m.geom_pos[ix.mesh_geom] - ix.park_pos[ix.mesh_geom])
    self._mesh_rest_quat = f32(m.geom_quat[ix.mesh_geom])
    # Which geoms take part in contacts that the helpers report: 0 ground, 1 tool, 2 + slot.
    ent = np.full(m.ngeom, -1, np.int32)
    ent[ix.plane_geom] = 0
    if ix.has_arm:
      ent[ix.ee_geoms] = 1
    for i in range(ix.num_slots):
      ent[ix.col_geom[i]] = 2 + i
    self._geom_entity = jnp.asarray(ent)
    ext = np.where(ix.type_extent > 0, ix.type_extent, 1.0)
    self._tables = dict(box=f32(ix.box_table), vbox=f32(ix.vis_box_table), ext=f32(ext), mass=f32(ix.type_mass),
                        fric=f32(ix.type_friction), collides=jnp.asarray(ix.type_collides),
                        boxvis=jnp.asarray(ix.type_box_visual), vtype=jnp.asarray(ix.variant_type),
                        vheight=f32(ix.variant_height), matid=jnp.asarray(ix.texture_matid),
                        rgba=f32(ix.texture_rgba))

  # ---------------------------------------------------------------------------- per-env fields
  def env_fields(self, layout: L.Layout, held_rel: jnp.ndarray | None = None) -> dict:
    """Per-env model fields (dict of field name -> array of the model field's shape)."""
    ix, t = self.ix, self._tables
    S, B = ix.num_slots, scene.MAX_BOXES
    ot = layout.obj_type
    scale = layout.size / t["ext"][ot]  # [S, 3]
    bt = t["box"][ot]  # [S, B, 10]
    bpos, bquat, bhalf = bt[..., :3] * scale[:, None], bt[..., 3:7], bt[..., 7:] * scale[:, None]
    used = (bt[..., 7:].max(-1) > 0) & layout.active[:, None]
    ident = jnp.array([1.0, 0, 0, 0])
    col_on = used & t["collides"][ot][:, None]
    vt = t["vbox"][ot]  # [S, B, 10]
    vpos, vquat, vhalf = vt[..., :3] * scale[:, None], vt[..., 3:7], vt[..., 7:] * scale[:, None]
    vbox_on = (vt[..., 7:].max(-1) > 0) & layout.active[:, None] & t["boxvis"][ot][:, None]
    # Mesh variant: the one of this type whose height is nearest to size[2].
    same = (t["vtype"][None, :] == ot[:, None])  # [S, V]
    err = jnp.where(same, jnp.abs(t["vheight"][None] - layout.size[:, 2:3]), jnp.inf)
    mesh_on = (jnp.arange(err.shape[1])[None] == jnp.argmin(err, -1)[:, None]) & same
    mesh_on = mesh_on & layout.active[:, None] & ~t["boxvis"][ot][:, None]

    cg, vg, mg = ix.col_geom, ix.vbox_geom, ix.mesh_geom
    park = self._park
    pos, quat, size = self._geom_pos0, self._geom_quat0, self._geom_size0
    pos = pos.at[cg].set(jnp.where(col_on[..., None], bpos, park[cg]))
    quat = quat.at[cg].set(jnp.where(col_on[..., None], bquat, ident))
    half = jnp.maximum(bhalf, 1e-4)
    size = size.at[cg].set(jnp.where(col_on[..., None], half, 1e-3))
    pos = pos.at[vg].set(jnp.where(vbox_on[..., None], vpos, park[vg]))
    quat = quat.at[vg].set(jnp.where(vbox_on[..., None], vquat, ident))
    size = size.at[vg].set(jnp.where(vbox_on[..., None], jnp.maximum(vhalf, 1e-4), 1e-3))
    pos = pos.at[mg].set(jnp.where(mesh_on[..., None], self._mesh_rest_pos, park[mg]))
    if ix.has_arm:  # park the end effector this env does not use
      tip, blade = ix.suction_tip_geom, ix.spatula_blade_geom
      use_suction = layout.ee == L.SUCTION
      pos = pos.at[tip].set(jnp.where(use_suction, self._geom_pos0[tip], park[tip]))
      pos = pos.at[blade].set(jnp.where(use_suction, park[blade], self._geom_pos0[blade]))
    rbound = self._geom_rbound0.at[cg].set(jnp.linalg.norm(size[cg], axis=-1))
    aabb = self._geom_aabb0.at[cg].set(jnp.concatenate([jnp.zeros_like(size[cg]), size[cg]], -1))
    aabb = aabb.at[vg].set(jnp.concatenate([jnp.zeros_like(size[vg]), size[vg]], -1))
    fric = self._geom_friction0.at[cg, 0].set(jnp.broadcast_to(t["fric"][ot][:, None], (S, B)))
    # Appearance: image textures via material (rgba white), colours via rgba; hidden: alpha 0.
    tex = layout.texture
    rgba_t = t["rgba"][tex]  # [S, 4]
    mat_t = t["matid"][tex]  # [S]
    rgba = self._geom_rgba0
    rgba = rgba.at[vg].set(jnp.where(vbox_on[..., None], rgba_t[:, None], 0.0))
    rgba = rgba.at[mg].set(jnp.where(mesh_on[..., None], rgba_t[:, None], 0.0))
    matid = self._geom_matid0
    matid = matid.at[vg].set(jnp.where(vbox_on, mat_t[:, None], -1))
    matid = matid.at[mg].set(jnp.where(mesh_on, mat_t[:, None], -1))
    mass = self._body_mass0.at[ix.slot_body].set(jnp.maximum(t["mass"][ot], 0.1))  # >= 0.1 kg: see scene._add_slot
    eq = self._eq_data0
    if ix.has_arm and held_rel is not None:  # weld: anchor1 0, anchor2 = slot pos in suction frame
      row = jnp.concatenate([jnp.zeros(3), held_rel[:3], held_rel[3:], jnp.ones(1)])
      eq = eq.at[ix.weld_eq, :11].set(jnp.broadcast_to(row, (S, 11)))
    out = dict(geom_pos=pos, geom_quat=quat, geom_size=size, geom_rbound=rbound, geom_aabb=aabb,
               geom_friction=fric, geom_rgba=rgba, geom_matid=matid, body_mass=mass, eq_data=eq)
    # MJX-Warp stores some fields in its own layout (geom_aabb as [ngeom, 2, 3]): match it.
    return {k: v.reshape(np.shape(getattr(self.mx, k))).astype(getattr(self.mx, k).dtype)
            for k, v in out.items()}

  def host_model(self, layout: L.Layout, out: mujoco.MjModel | None = None) -> mujoco.MjModel:
    """A MuJoCo C model with ONE env's fields written in (CPU rendering and C cross-checks)."""
    out = out if out is not None else _copy_model(self.m)
    f = jax.device_get(jax.jit(self.env_fields)(layout))
    for k, v in f.items():
      getattr(out, k)[...] = np.asarray(v).reshape(getattr(out, k).shape)
    return out


def _copy_model(m):
  import copy
  return copy.deepcopy(m)
