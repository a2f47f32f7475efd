"""Configuration, state and motion plans of the VIMA primitives (spec §1.5, §1.6), on ONE env.

Pure functions of arrays: no world, no physics. The per-step controllers are in
`vimajax.control`; `vimajax.primitives` runs both in the MJX world (and describes the stages).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from vimajax import ik
from vimajax import kinematics as kin

POS_LOW, POS_HIGH = (0.25, -0.5), (0.75, 0.5)  # §1.5 action bounds (x, y)
PICK, PUSH = 0, 1
ST_APPROACH, ST_CARRY, ST_PLACE, ST_RETREAT, ST_DONE = 0, 1, 2, 3, 4  # controller stages


@dataclasses.dataclass(frozen=True)
class PrimitiveConfig:
  max_steps: int = 200  # loop bound (physics steps) of the pick-place (issue 3 budget)
  push_max_steps: int = 240  # of the push: a 40 cm push takes ~200 steps, 50 cm ~235
  dt: float = 1.0 / 240.0  # the world's physics step (vimajax.world)
  top_height: float = 0.32  # pre-pick / pre-place height (§1.6); cap of every motion
  push_top_height: float = 0.31
  # m kept between the blade's tip and the highest object top while the push's approach moves the
  # blade across an object to the push start (`control._push_approach`; otherwise, and before,
  # the start height is `clearance`, where the last push's retreat ends). Between pushes the move
  # passes over blocks (the one just pushed, the next one): the H100 and H200 flung ~11% of such
  # blocks out of the workspace (MJX-Warp, task 13), though on the CPU the blade cleared them by
  # 2.9-3.1 cm. <= `clearance`: the approach of before.
  push_transfer_clear: float = 0.08
  transfer_margin: float = 0.01  # m: a move within this of an object's footprint passes over it
  transfer_dip: float = 0.003  # m ... if it comes this much nearer than at its start and its end
  rise_overlap: float = 0.15  # blend progress (u) by which the rise to that height is done
  transfer_tol: float = 0.002  # m: the rise counts as done this near the transfer height
  low_start_tol: float = 0.005  # m: a push starting this far below `clearance` rises first too
  push_height: float = 0.005
  column: tuple = (0.32, 0.24, 0.17, 0.11, 0.07, 0.04, 0.015, -0.01, -0.03)  # IK heights
  min_column_height: float = 0.17  # every waypoint up to here must be reachable
  push_waypoints: int = 8
  v_fast: float = 2.4  # m/s, free descent and lift
  v_slow: float = 0.4  # m/s, final approach to a contact
  v_up: float = 2.4  # m/s, lifts and retreats
  slow_zone: float = 0.015  # m above the expected contact kept by the hover height
  hover: float = 0.015  # m above the slow zone where the tip waits until it is over its target
  align_tol: float = 0.001  # m: tip within this of the target xy before the final descent
  hover_wait: int = 16  # steps: ... or after waiting this long at the hover height
  push_align_tol: float = 0.01  # m: the same for the blade (it starts 2 cm behind the objects)
  push_hover_wait: int = 6
  clearance: float = 0.03  # m kept between the carried bottom and every object top
  lift_clear: float = 0.01  # m the held object rises before the move across starts
  swing_speed: float = 0.03  # m/s: the held object swings slower than this before the descent
  retreat: float = 0.03  # m above the highest object where the retreat ends
  joint_speed: tuple = (9.0, 9.0, 9.0, 15.0, 15.0, 24.0)  # rad/s caps for the column blends
  min_blend_steps: int = 20
  # Pick-place schedule deadlines (steps since the primitive began), so it ends within max_steps:
  blend_budget: int = 110  # approach + carry blends together; a longer pair runs faster
  descent_deadline: int = 150  # the carry's hover wait ends here (descent starts) ...
  min_hover: int = 4  # ... after at least this many steps at the hover
  release_deadline: int = 172  # the place releases here ...
  min_rest: int = 4  # ... after at least this many steps resting
  settle_deadline: int = 196  # the retreat, once up, ends here even if objects still move
  push_speed: float = 0.9  # m/s, cruise speed of the push
  push_accel: float = 10.0  # m/s^2 speeding up behind the objects
  push_decel: float = 6.0  # m/s^2 slowing down: below friction (~g) so objects stop with it
  push_touch_speed: float = 0.3  # m/s: blade speed when it meets an object
  push_brake: float = 10.0  # m/s^2: braking towards the next object ahead
  push_backoff: float = 0.006  # m the blade backs off along -d at the end, before it lifts
  backoff_steps: int = 6
  still_vz: float = 0.01  # m/s: a retreat (push or pick-place) ends once its commanded z has stopped
  touch_gap: float = 0.004  # m: an object nearer than this to the blade counts as being pushed
  blade_half_width: float = 0.025
  blade_half_thickness: float = 0.0025
  settle_speed: float = 5e-3
  release_spin: float = 0.1  # rad/s: release once the held object turns slower than this ...
  release_speed: float = 0.02  # m/s: ... and moves slower than this (no bounce on release) ...
  release_wait: int = 12  # ... or after this many steps resting on the surface
  place_lift: float = 0.001  # m above the tip height at touch where the place holds
  # Velocity feed-forward (s): joint damping / kp, so a position servo has no velocity lag.
  # Empty: read from the world's model.
  lead: tuple = ()
  # Acceleration feed-forward: arm mass matrix / kp (36 values, row-major) at a mid-workspace
  # pose, and d(tool yaw)/dq (6) there, for the held object's yaw inertia. Empty: from the model.
  accel_ff: tuple = ()
  yaw_jac: tuple = ()
  obj_inertia: float = 1.0  # kg m^2 about z of a held object (VIMA's URDF value, spec 3.3)
  kp: tuple = (1.0,) * 6  # actuator gains (from the model)
  ff_clip: float = 0.05  # rad: bound of the acceleration feed-forward per joint
  z_accel: float = 60.0  # m/s^2: bound of the commanded vertical acceleration
  contact_decel: float = 10.0  # m/s^2: braking towards an expected contact, down to v_slow


@struct.dataclass
class Sense:
  """What the controller reads each step (one env; S object slots)."""
  tip_z: jnp.ndarray  # [] tool-tip height
  tip_xy: jnp.ndarray  # [2] tool-tip position
  tip_slot: jnp.ndarray  # int32 [] a slot the tip touches, -1 if none
  tip_any: jnp.ndarray  # bool [] tip touches anything (ground included)
  held: jnp.ndarray  # int32 [] held slot, -1 if none
  held_touch: jnp.ndarray  # bool [] held object touches anything but the tool
  held_bottom: jnp.ndarray  # [] lowest point of the held object (tip_z - 5 mm if none)
  held_spin: jnp.ndarray  # [] angular speed of the held object (0 if none)
  xy: jnp.ndarray  # [S, 2] object centres
  top: jnp.ndarray  # [S] highest point of each active object (-1 inactive)
  radius: jnp.ndarray  # [S] footprint radius
  half_xy: jnp.ndarray  # [S, 2] footprint half size (object frame)
  yaw: jnp.ndarray  # [S] object yaw
  speed: jnp.ndarray  # [] max linear speed of the movable objects
  bad: jnp.ndarray  # bool [] non-finite physics state


@struct.dataclass
class Ctrl:
  stage: jnp.ndarray  # int32 []
  t: jnp.ndarray  # int32 [] steps in the stage
  u: jnp.ndarray  # [] blend progress 0..1 (smoothed with min-jerk); push: metres pushed
  v: jnp.ndarray  # [] push speed (m/s)
  z: jnp.ndarray  # [] commanded tool-tip height
  vz: jnp.ndarray  # [] its rate (m/s)
  down: jnp.ndarray  # bool [] the final descent of the stage has begun (latched)
  wait: jnp.ndarray  # int32 [] steps the stage has waited with its blend done
  q_start: jnp.ndarray  # [6]
  q_ref: jnp.ndarray  # [6] previous joint reference (for the velocity feed-forward)
  q_ref2: jnp.ndarray  # [6] the one before (for the acceleration feed-forward)
  grasped: jnp.ndarray  # bool []
  done: jnp.ndarray  # bool []
  failed: jnp.ndarray  # bool []
  steps: jnp.ndarray  # int32 []
  limit: jnp.ndarray  # int32 [] step bound of the primitive (its kind's max_steps)


def _minjerk(u):
  u = jnp.clip(u, 0.0, 1.0)
  return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def clip_action(action: dict) -> tuple[dict, jnp.ndarray]:
  """Clips positions to the bounds and quaternions to [-1, 1] (§1.5, §9.4). Returns
  (clipped action, bool [] True when a value was NaN; NaNs are replaced so physics stays finite)."""
  keys = ("pose0_position", "pose0_rotation", "pose1_position", "pose1_rotation")
  missing = [k for k in keys if k not in action]
  if missing:
    raise KeyError(f"action lacks {missing}; valid keys: {', '.join(keys)}")
  out, bad = {}, jnp.asarray(False)
  for k in keys:
    v = jnp.asarray(action[k], jnp.float32)
    bad = bad | ~jnp.all(jnp.isfinite(v))
    if k.endswith("position"):
      v = jnp.clip(jnp.nan_to_num(v, nan=0.5), jnp.array(POS_LOW), jnp.array(POS_HIGH))
    else:
      v = jnp.clip(jnp.nan_to_num(v, nan=0.0), -1.0, 1.0)
      v = jnp.where(jnp.all(v == 0.0), jnp.array([0.0, 0, 0, 1]), v)
    out[k] = v
  return out, bad


# ------------------------------------------------------------------------------------ IK plans
def _column(cfg, xy, yaw, seed):
  """Joint waypoints over `xy` at the `cfg.column` heights, solved top down, each IK seeded with
  the last reachable waypoint above it (the first with `seed`), so that the column keeps one IK
  branch and one 2pi representative per joint: the controllers interpolate it in joint space
  (`_at_height`), and a push descends between its 1.5 cm and -1 cm waypoints to 5 mm. Seeding
  every height with `seed` alone let the nearest branch change down the column when `seed` (the
  last primitive's end) was far away: a wrist flip or a joint 2pi off between two waypoints of
  the descent, up to 2.5 rad of joint reference in its last centimetre, and the blade whipped
  over the blocks (every task-13 miss of the CPU MJX-Warp runs of sessions 20-21).
  -> (q [K, 6], ok bool [])."""
  h = jnp.asarray(cfg.column, jnp.float32)

  def down(s, hk):
    q, ok, _, _ = ik.solve(jnp.concatenate([xy, hk[None]]), yaw, s, wrap=False)
    return jnp.where(ok, q, s), (q, ok)

  _, (q, ok) = jax.lax.scan(down, jnp.asarray(seed, jnp.float32), h)
  # Heights above the reach (far corners) reuse the highest reachable waypoint.
  for k in range(h.shape[0] - 2, -1, -1):
    q = q.at[k].set(jnp.where(ok[k], q[k], q[k + 1]))
  return q, jnp.all(jnp.where(h <= cfg.min_column_height, ok, True))


def _at_height(cfg, col, z):
  """Piecewise-linear joint interpolation of a column at height z. col [K, 6] -> [6]."""
  h = jnp.asarray(cfg.column[::-1], jnp.float32)
  return jax.vmap(lambda c: jnp.interp(z, h, c[::-1]), in_axes=1)(col)


def _blend_steps(cfg, qa, qb):
  """Steps for a min-jerk blend qa -> qb under the joint speed caps (peak = 1.875 x mean)."""
  t = jnp.max(1.875 * jnp.abs(qb - qa) / jnp.asarray(cfg.joint_speed)) / cfg.dt
  return jnp.maximum(jnp.ceil(t), cfg.min_blend_steps)


def _budget_blends(cfg, b0, b1):
  """Blend steps (approach b0, carry b1) shortened so that b0 + b1 <= `blend_budget`: the part of
  each above `min_blend_steps` shrinks by one factor (joint speeds rise by at most
  b / shortened b). Pairs within the budget are unchanged. -> (b0 [], b1 [])."""
  lo = float(cfg.min_blend_steps)
  excess = jnp.maximum(b0 + b1 - 2.0 * lo, 1e-6)
  f = jnp.minimum(1.0, (cfg.blend_budget - 2.0 * lo) / excess)
  return jnp.floor(lo + (b0 - lo) * f), jnp.floor(lo + (b1 - lo) * f)


def _top_at(sense, xy, exclude):
  """Estimated surface height under xy (ground 0), ignoring slot `exclude`."""
  s = jnp.arange(sense.top.shape[0])
  near = jnp.linalg.norm(sense.xy - xy, axis=-1) < sense.radius + 0.01
  return jnp.max(jnp.where(near & (s != exclude), sense.top, 0.0), initial=0.0)


def _max_top(sense, exclude):
  s = jnp.arange(sense.top.shape[0])
  return jnp.max(jnp.where(s != exclude, sense.top, 0.0), initial=0.0)


@struct.dataclass
class Plan:
  kind: int = struct.field(pytree_node=False)
  col0: jnp.ndarray  # [K, 6] column over pose0 (pick / push start)
  col1: jnp.ndarray  # [K, 6] column over pose1 (place / push end)
  seg: jnp.ndarray  # [W, 6] push segment at push height (push only; else zeros)
  xy0: jnp.ndarray  # [2]
  xy1: jnp.ndarray  # [2]
  blend0: jnp.ndarray  # [] steps of the approach blend
  blend1: jnp.ndarray  # [] steps of the move blend (pick-place) / push length in m (push)
  ok: jnp.ndarray  # bool [] every waypoint reachable and the action finite
  # Push: column over where the tool tip stands at the start (the approach's rise) and the tip's
  # height there (FK of q_start); rise_ok: that column is reachable. Pick-place: unused (zeros).
  col_from: jnp.ndarray  # [K, 6]
  z_from: jnp.ndarray  # []
  rise_ok: jnp.ndarray  # bool []


def plan_pick_place(cfg: PrimitiveConfig, action: dict, q_start) -> Plan:
  a, bad = clip_action(action)
  # The cup is round: only the turn pose1 - pose0 matters (§1.6 step 8), not the yaw at the pick.
  # Picking at the tool's current yaw and turning by the wrapped difference spares the wrist up to
  # pi of rotation before the pick and keeps the carried turn within pi.
  _, r_now = kin.fk_tool_tip(q_start)
  yaw_now = jnp.arctan2(r_now[1, 0], r_now[0, 0])
  turn = kin.wrap_angle(kin.quat_xyzw_to_yaw(a["pose1_rotation"]) -
                        kin.quat_xyzw_to_yaw(a["pose0_rotation"]))
  col0, ok0 = _column(cfg, a["pose0_position"], yaw_now, q_start)
  col1, ok1 = _column(cfg, a["pose1_position"], yaw_now + turn, col0[0])
  b0, b1 = _budget_blends(cfg, _blend_steps(cfg, q_start, col0[0]),
                          _blend_steps(cfg, col0[0], col1[0]))
  return Plan(PICK, col0, col1, jnp.zeros((cfg.push_waypoints, 6)), a["pose0_position"],
              a["pose1_position"], b0, b1, ok0 & ok1 & ~bad, jnp.zeros_like(col0),
              jnp.float32(0.0), jnp.asarray(False))


def plan_push(cfg: PrimitiveConfig, action: dict, q_start) -> Plan:
  a, bad = clip_action(action)
  p0, p1 = a["pose0_position"], a["pose1_position"]
  delta = p1 - p0
  length = jnp.linalg.norm(delta)
  d = jnp.where(length > 1e-6, delta / jnp.maximum(length, 1e-6), jnp.array([1.0, 0.0]))
  p0, p1 = p0 - 0.02 * d, p1 - 0.05 * d  # §1.6: start 2 cm behind, stop 5 cm short
  # Blade face perpendicular to d (the quaternions are ignored). The blade is a box centred on the
  # tool axis, so yaw and yaw + pi are the same blade: take the one nearer the tool's current yaw
  # (the wrist turns at most pi / 2 on the way in).
  yaw = jnp.arctan2(d[1], d[0])
  p_now, r_now = kin.fk_tool_tip(q_start)
  yaw_now = jnp.arctan2(r_now[1, 0], r_now[0, 0])
  flip = jnp.abs(kin.wrap_angle(yaw_now - yaw)) > 0.5 * jnp.pi
  yaw = jnp.where(flip, yaw + jnp.pi, yaw)
  col0, ok0 = _column(cfg, p0, yaw, q_start)
  w = jnp.linspace(0.0, 1.0, cfg.push_waypoints)
  pts = jnp.concatenate([p0 + w[:, None] * (p1 - p0),
                         jnp.full((cfg.push_waypoints, 1), cfg.push_height)], -1)
  seed = _at_height(cfg, col0, jnp.float32(cfg.push_height))
  seg, oks, _, _ = jax.vmap(lambda p: ik.solve(p, yaw, seed, wrap=False))(pts)
  col1, ok1 = _column(cfg, p1, yaw, seg[-1])
  push_len = jnp.linalg.norm(p1 - p0)  # under 3 cm apart, p1 - 5 cm d lies behind: pushes back
  # The approach first lifts the blade over where it stands (`push_transfer_clear`), along this
  # column, seeded with q_start so that it keeps the arm's branch. Unreachable: no lift.
  col_from, ok_from = _column(cfg, p_now[:2], yaw_now, q_start)
  return Plan(PUSH, col0, col1, seg, p0, p1, _blend_steps(cfg, q_start, col0[0]), push_len,
              ok0 & ok1 & jnp.all(oks) & ~bad, col_from, p_now[2], ok_from)


def step_limit(cfg: PrimitiveConfig, kind: int) -> int:
  """The loop bound (physics steps) of a primitive kind (PICK / PUSH)."""
  return cfg.max_steps if kind == PICK else cfg.push_max_steps


def init_ctrl(plan: Plan, q_start, tip_z, top_height, limit: int) -> Ctrl:
  z = jnp.minimum(jnp.maximum(tip_z, 0.0), top_height)
  return Ctrl(stage=jnp.asarray(ST_APPROACH, jnp.int32), t=jnp.asarray(0, jnp.int32),
              u=jnp.float32(0.0), v=jnp.float32(0.0), z=jnp.asarray(z, jnp.float32),
              vz=jnp.float32(0.0), down=jnp.asarray(False), wait=jnp.asarray(0, jnp.int32),
              q_start=q_start, q_ref=q_start, q_ref2=q_start,
              grasped=jnp.asarray(False), done=~plan.ok, failed=~plan.ok,
              steps=jnp.asarray(0, jnp.int32), limit=jnp.asarray(limit, jnp.int32))
