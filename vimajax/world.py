"""The World API: one compiled MJX program for every combination of objects.

`World.reset(layout)` and `World.step(state, ctrl)` are pure functions on ONE env. Per-env variation
is data: `env_fields(layout)` computes the per-env model fields (geom size/pos/quat/rbound/aabb/
friction/rgba/matid, body mass, weld data) inside jit and `model(state)` swaps them into the shared
`mjx.Model` closed over by the program. `batch_reset` / `batch_step` are the only vmap.

Suction hook: `attach(state, slot)` activates the per-slot weld `hold{slot}` (suction body -> slot
body) with the current relative pose; `release(state)` deactivates it. Fixed (static) objects and
unused slots are held at their spawn / park pose by overwriting qpos/qvel after every physics step.

The configuration (`WorldConfig`, `WorldError`, graph modes) lives in `vimajax.world_config` and
the per-env model fields (`env_fields`, `host_model`) in `vimajax.world_fields`, the base class of
`World`; this module re-exports their names.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from vimajax import layout as L
from vimajax import scene
from vimajax import shared_contacts
from vimajax.numerics import full_precision
from vimajax.world_config import (  # noqa: F401
    GRAPH_MODES, IMPLS, WorldConfig, WorldError, _graph_mode)
from vimajax.world_fields import WorldFields, _copy_model  # noqa: F401


@struct.dataclass
class WorldState:
  """One env. Shapes are per env (a batch adds a leading axis)."""
  data: mjx.Data
  layout: L.Layout
  hold_qpos: jnp.ndarray  # float [S, 7] pose enforced for fixed / inactive slots
  held: jnp.ndarray  # int32 [] slot welded to the suction cup, -1 if none
  held_rel: jnp.ndarray  # float [7] slot pose in the suction body frame (pos, quat wxyz)
  world_id: jnp.ndarray  # int32 [] index in the batch (warp contact lookup)


def _quat_yaw(yaw):
  return jnp.stack([jnp.cos(yaw / 2), 0 * yaw, 0 * yaw, jnp.sin(yaw / 2)], -1)


def _quat_mul(a, b):
  aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
  bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
  return jnp.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                    aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], -1)


def _quat_conj(q):
  return q * jnp.array([1.0, -1.0, -1.0, -1.0])


class World(WorldFields):
  """The batched heterogeneous VIMA tabletop. Construct once (host work), then jit its methods."""

  def __init__(self, config: WorldConfig = WorldConfig()):
    if config.impl not in IMPLS:
      raise WorldError(f"unknown impl {config.impl!r}; valid: {', '.join(IMPLS)}")
    if config.graph_mode not in GRAPH_MODES:
      raise WorldError(f"unknown graph_mode {config.graph_mode!r}; valid: {', '.join(GRAPH_MODES)}")
    self.config = config
    self.m, self.ix = scene.build(config.num_slots, config.with_arm, config.max_contact_points,
                                  config.max_geom_pairs)
    if config.impl == "jax":
      self.mx = mjx.put_model(self.m, impl="jax")
      self._d0 = mjx.make_data(self.mx)
    else:
      unknown = shared_contacts.unknown_shared_fields()
      if unknown:  # select_batch would keep them whole across a refill (vimajax.shared_contacts)
        raise WorldError(f"this mujoco_warp shares Data leaves select_batch does not know: "
                         f"{unknown}")
      self.mx = mjx.put_model(self.m, impl="warp", graph_mode=_graph_mode(
          config.graph_mode, jax.default_backend()))
      self._d0 = mjx.make_data(self.m, impl="warp",
                               naconmax=config.naconmax_per_env * config.num_envs,
                               njmax=config.njmax_per_env)
    self._build_tables()

  # ---------------------------------------------------------------------------- per-env model
  def model(self, state_or_layout) -> mjx.Model:
    """The shared mjx.Model with this env's fields swapped in."""
    if isinstance(state_or_layout, WorldState):
      f = self.env_fields(state_or_layout.layout, state_or_layout.held_rel)
    else:
      f = self.env_fields(state_or_layout)
    return self.mx.replace(**f)

  # ---------------------------------------------------------------------------- reset / step
  def slot_hold_pose(self, layout: L.Layout) -> jnp.ndarray:
    """float [S, 7]: spawn pose (pos, quat wxyz) of active slots, a park pose for unused ones."""
    S = self.ix.num_slots
    park = jnp.stack([10.0 + jnp.arange(S), jnp.full(S, 10.0), jnp.full(S, 1.0)], -1)
    pos = jnp.where(layout.active[:, None], layout.pos, park)
    quat = jnp.where(layout.active[:, None], _quat_yaw(layout.yaw), jnp.array([1.0, 0, 0, 0]))
    return jnp.concatenate([pos, quat], -1)

  def reset_qpos(self, layout: L.Layout, arm_qpos: jnp.ndarray | None = None) -> jnp.ndarray:
    """float [nq]: objects at their layout poses, arm at home (or `arm_qpos`)."""
    ix = self.ix
    qpos = jnp.asarray(self.m.qpos0, jnp.float32).at[ix.slot_qpos].set(self.slot_hold_pose(layout))
    if ix.has_arm:
      arm = jnp.asarray(ix.home_qpos if arm_qpos is None else arm_qpos, jnp.float32)
      qpos = qpos.at[ix.arm_qpos].set(arm)
    return qpos

  @full_precision
  def reset(self, layout: L.Layout, arm_qpos: jnp.ndarray | None = None,
            world_id: jnp.ndarray | int = 0) -> WorldState:
    """Writes the layout: objects at their spawn poses at rest, arm at home (or `arm_qpos`)."""
    ix = self.ix
    hold = self.slot_hold_pose(layout)
    qpos = self.reset_qpos(layout, arm_qpos)
    d = self._d0
    if ix.has_arm:
      d = d.replace(ctrl=qpos[ix.arm_qpos])
    d = d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel),
                  eq_active=jnp.zeros_like(d.eq_active))
    state = WorldState(data=d, layout=layout, hold_qpos=hold, held=jnp.asarray(-1, jnp.int32),
                       held_rel=jnp.array([0.0, 0, 0, 1, 0, 0, 0]),
                       world_id=jnp.asarray(world_id, jnp.int32))
    # MJX-JAX: kinematics only (poses, sites): contacts appear after the first step. MJX-Warp has
    # no separate camlight, and its batch renderer reads the camera frames: a full forward pass.
    fwd = mjx.kinematics if self.config.impl == "jax" else mjx.forward
    return state.replace(data=fwd(self.model(state), d))

  @full_precision
  def step(self, state: WorldState, ctrl: jnp.ndarray | None = None, nstep: int = 1) -> WorldState:
    """Advances `nstep` physics steps of 1/240 s with arm joint targets `ctrl` [6]."""
    mx = self.model(state)
    d = state.data if ctrl is None else state.data.replace(ctrl=ctrl)
    still = (~state.layout.active) | state.layout.fixed  # [S]
    qa, da = self.ix.slot_qpos, self.ix.slot_dof

    def one(d, _):
      d = mjx.step(mx, d)
      qpos = d.qpos.at[qa].set(jnp.where(still[:, None], state.hold_qpos, d.qpos[qa]))
      qvel = d.qvel.at[da].set(jnp.where(still[:, None], 0.0, d.qvel[da]))
      return d.replace(qpos=qpos, qvel=qvel), None

    d, _ = jax.lax.scan(one, d, None, length=nstep)
    return state.replace(data=d)

  @full_precision
  def settle(self, state: WorldState, max_steps: int = 1000, tol: float = 5e-3,
             chunk: int = 10) -> tuple[WorldState, jnp.ndarray]:
    """Steps (arm ctrl unchanged) until every movable object is slower than `tol` m/s, in chunks
    of `chunk` steps, at most `max_steps` (spec 1.6 settle). Returns (state, steps taken).
    Under vmap on MJX-Warp use `batch_settle` instead (see there)."""
    def cond(c):
      s, n = c
      return (n < max_steps) & (self.max_object_speed(s) >= tol)

    def body(c):
      s, n = c
      return self.step(s, None, chunk), n + chunk

    return jax.lax.while_loop(cond, body, (state, jnp.asarray(0, jnp.int32)))

  def merge(self, take: jnp.ndarray, other: WorldState, base: WorldState) -> WorldState:
    """Per-env select of two states of ONE env: `other` where `take`, else `base`. Data merges by
    `Data.where`, which keeps `base`'s MJX-Warp contact buffer (one unbatched buffer for all
    worlds): a plain tree map of `jnp.where` would broadcast it and break the next Warp call."""
    pick = lambda a, b: jnp.where(take, a, b)
    rest = {f.name: jax.tree.map(pick, getattr(other, f.name), getattr(base, f.name))
            for f in dataclasses.fields(WorldState) if f.name != "data"}
    return base.replace(data=base.data.where(take, other.data), **rest)

  def select_batch(self, take: jnp.ndarray, new: WorldState, old: WorldState) -> WorldState:
    """Per env of a BATCH [B]: `new` where take bool [B], else `old` (an env slot that starts a
    new episode takes its fresh reset). On MJX-Warp the contact buffer, one for all worlds, is
    merged too: old's contacts of the worlds kept, new's of the worlds taken. Keeping old's whole
    buffer (as `merge` does) would hand a taken world the contacts of its PREVIOUS state, which
    `contacts` reports until the next physics step: a suction tip 'touching' an object at once."""
    per_env = shared_contacts.per_env_leaf(self.config.impl)

    def one(path, n, o):
      if not per_env(path):
        return o
      t = take.reshape(take.shape + (1,) * (o.ndim - take.ndim))
      return jnp.where(t, n, o)

    out = jax.tree_util.tree_map_with_path(one, new, old)
    if self.config.impl != "warp":
      return out
    return out.replace(data=out.data.replace(
        _impl=shared_contacts.merge(take, new.data._impl, old.data._impl, out.data._impl)))

  def put_batch(self, base: WorldState, slots: jnp.ndarray, new: WorldState) -> WorldState:
    """A BATCH `base` [B] with rows slots int [R] set to `new` [R] (e.g. a reset vmapped over R
    lanes); a slot >= B is dropped. On MJX-Warp the contact buffer is merged as in `select_batch`:
    new's contacts, tagged by lane (0..R-1), are re-tagged with their slots and replace those
    worlds' contacts in base's buffer; a dropped lane's contacts are dropped."""
    per_env = shared_contacts.per_env_leaf(self.config.impl)
    out = jax.tree_util.tree_map_with_path(
        lambda p, b, n: b.at[slots].set(n, mode="drop") if per_env(p) else b, base, new)
    if self.config.impl != "warp":
      return out
    batch = base.data.qpos.shape[0]
    take = jnp.zeros(batch, bool).at[slots].set(True, mode="drop")
    lanes = shared_contacts.relabel(new.data._impl, jnp.where(slots < batch, slots, -1))
    return out.replace(data=out.data.replace(
        _impl=shared_contacts.merge(take, lanes, base.data._impl, out.data._impl)))

  def arm_qpos(self, state: WorldState) -> jnp.ndarray:
    """float [6]: the UR5 joint angles (shoulder_pan ... wrist_3)."""
    return state.data.qpos[self.ix.arm_qpos]

  # ---------------------------------------------------------------------------- suction hook
  @full_precision
  def attach(self, state: WorldState, slot: jnp.ndarray) -> WorldState:
    """Welds `slot` to the suction cup at the current relative pose: only an active, movable slot
    of a suction env, and only when nothing is held; otherwise returns the state unchanged."""
    ix, d = self.ix, state.data
    if not ix.has_arm:
      raise WorldError("attach needs the arm (WorldConfig.with_arm=True)")
    slot = jnp.asarray(slot, jnp.int32)
    lay = state.layout
    ok = lay.active[slot] & ~lay.fixed[slot] & (state.held < 0) & (lay.ee == L.SUCTION)
    sb, ob = ix.suction_body, jnp.asarray(ix.slot_body)[slot]
    rel_p = d.xmat[sb].T @ (d.xpos[ob] - d.xpos[sb])
    rel_q = _quat_mul(_quat_conj(d.xquat[sb]), d.xquat[ob])
    eq = d.eq_active.at[jnp.asarray(ix.weld_eq)[slot]].set(True)
    return state.replace(
        data=d.replace(eq_active=jnp.where(ok, eq, d.eq_active)),
        held=jnp.where(ok, slot, state.held),
        held_rel=jnp.where(ok, jnp.concatenate([rel_p, rel_q]), state.held_rel))

  def release(self, state: WorldState) -> WorldState:
    d = state.data
    return state.replace(data=d.replace(eq_active=jnp.zeros_like(d.eq_active)),
                         held=jnp.asarray(-1, jnp.int32))

  # ---------------------------------------------------------------------------- queries
  def object_poses(self, state: WorldState) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Slot body poses: pos [S, 3], quat [S, 4] (wxyz) of the object frame (bbox centre)."""
    b = self.ix.slot_body
    return state.data.xpos[b], state.data.xquat[b]

  @full_precision
  def tool_tip_pose(self, state: WorldState) -> tuple[jnp.ndarray, jnp.ndarray]:
    """tool_tip site: pos [3], rotation matrix [3, 3] (identity = tool pointing down)."""
    s = self.ix.tool_tip_site
    return state.data.site_xpos[s], state.data.site_xmat[s].reshape(3, 3)

  def contacts(self, state: WorldState) -> jnp.ndarray:
    """bool [S + 2, S + 2] symmetric: entities 0 ground, 1 tool tip (the env's EE), 2 + i slot i."""
    n = self.ix.num_slots + 2
    d = state.data
    if self.config.impl == "jax":
      c = d._impl.contact
      return _touch_matrix(self._geom_entity, c.geom, c.dist < self.config.touch_dist, n)
    # MJX-Warp keeps one contact buffer for all worlds (unbatched even under vmap). The matrices
    # of ALL worlds are built from it in one pass, which vmap leaves unbatched (computed once per
    # batch, not once per env), and this env's matrix is picked by its world id.
    imp = d._impl
    live = ((jnp.arange(imp.contact__dist.shape[0]) < imp.nacon.reshape(-1)[0])
            & (imp.contact__dist < self.config.touch_dist))
    every = _touch_matrix(self._geom_entity, imp.contact__geom, live, n,
                          world=imp.contact__worldid, num_worlds=self.config.num_envs)
    return every[state.world_id]

  def tip_touches(self, state: WorldState) -> jnp.ndarray:
    """bool [S + 1]: the tool tip touches slot i ([:S]) / anything at all ([S], ground included)."""
    c = self.contacts(state)[1]
    return jnp.concatenate([c[2:], c.any(keepdims=True)])

  def slot_touches_other(self, state: WorldState, slot: jnp.ndarray) -> jnp.ndarray:
    """bool []: slot touches anything (ground or another slot) other than the tool."""
    row = self.contacts(state)[2 + jnp.asarray(slot)]
    return row.at[1].set(False).any()

  def max_object_speed(self, state: WorldState) -> jnp.ndarray:
    """float []: max linear speed of the active movable slots (the settle test of spec 1.6)."""
    v = jnp.linalg.norm(state.data.qvel[self.ix.slot_dof[:, :3]], axis=-1)
    movable = state.layout.active & ~state.layout.fixed
    return jnp.max(jnp.where(movable, v, 0.0))

  # ---------------------------------------------------------------------------- batching
  @functools.cached_property
  def batch_reset(self):
    """jit(vmap(reset)) over layouts [N, ...]; world ids are 0..N-1."""
    def f(layouts):
      n = layouts.obj_type.shape[0]
      if self.config.impl == "warp" and n > self.config.num_envs:
        raise WorldError(f"a batch of {n} envs on MJX-Warp needs WorldConfig(num_envs >= {n}) "
                         f"(contact buffer and render context size); got {self.config.num_envs}")
      return jax.vmap(lambda l, i: self.reset(l, world_id=i))(layouts, jnp.arange(n))
    return jax.jit(f)

  @functools.cached_property
  def batch_settle(self):
    """jit: `settle` on a batch [N], as ONE while_loop over a vmapped chunk that stops when every
    env has settled; settled envs stand still. Works on MJX-JAX and MJX-Warp (whose unbatched
    contact buffer cannot pass through a vmapped per-env while_loop).
    (states [N], max_steps, tol, chunk static) -> (states [N], steps int32 [N])."""
    def f(states, max_steps=1000, tol=5e-3, chunk=10):
      speed = jax.vmap(self.max_object_speed)
      live = lambda s, n: (n < max_steps) & (speed(s) >= tol)

      def body(c):
        s, n = c
        on = live(s, n)
        s2 = jax.vmap(lambda a: self.step(a, None, chunk))(s)
        return jax.vmap(self.merge)(on, s2, s), n + jnp.where(on, chunk, 0)

      n0 = jnp.zeros(states.held.shape, jnp.int32)
      return jax.lax.while_loop(lambda c: jnp.any(live(*c)), body, (states, n0))
    return jax.jit(f, static_argnums=(1, 2, 3))

  @functools.cached_property
  def batch_step(self):
    """jit(vmap(step)) with ctrl [N, 6]; `nstep` static."""
    return jax.jit(jax.vmap(self.step, in_axes=(0, 0, None)), static_argnums=2)


def _touch_matrix(entity, geom, on, n, world=None, num_worlds=1):
  """Contact pairs -> bool [n, n] (or [num_worlds, n, n] given each contact's world)."""
  e1, e2 = entity[geom[:, 0]], entity[geom[:, 1]]
  on = on & (e1 >= 0) & (e2 >= 0)
  e1, e2 = jnp.where(on, e1, 0), jnp.where(on, e2, 0)
  if world is None:
    return jnp.zeros((n, n), bool).at[e1, e2].max(on).at[e2, e1].max(on)
  w = jnp.where(on, world, 0)
  mat = jnp.zeros((num_worlds, n, n), bool)
  return mat.at[w, e1, e2].max(on, mode="drop").at[w, e2, e1].max(on, mode="drop")
