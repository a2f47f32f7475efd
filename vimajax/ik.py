"""Inverse kinematics of the UR5 tool tip for the poses VIMA uses: tool straight down, any yaw.

`solve` is the batched path: the UR closed form (8 branches: shoulder, wrist, elbow), the branch
nearest to `q_init` among those inside the joint limits, optional damped-least-squares refinement
on the hand-written FK. It is pure JAX with fixed work, so it jits and vmaps.
`mink_solve` is the reference: mink's differential IK on the MuJoCo model, on the CPU, one target.

A target is *reachable* when some branch exists (every acos argument within [-1, 1]) that keeps
joints 1-2 inside VIMA's limits (spec §1.3): that is `ok`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vimajax import kinematics as kin
from vimajax.numerics import full_precision

_D1, _D4, _D5, _D6 = (float(kin.DH_D[i]) for i in (0, 3, 4, 5))
_A2, _A3 = float(kin.DH_A[1]), float(kin.DH_A[2])
OK_POS_TOL = 1e-4  # m; the closed form is exact up to float32 rounding (~1e-6)
OK_ROT_TOL = 1e-3  # rad


def _inv(t):
  """Inverse of a rigid transform. [4, 4] -> [4, 4]."""
  r, p = t[:3, :3], t[:3, 3]
  out = jnp.zeros_like(t).at[:3, :3].set(r.T).at[:3, 3].set(-r.T @ p)
  return out.at[3, 3].set(1.0)


def _dh(theta, i):
  return kin.dh_transform(theta, kin.DH_D[i], kin.DH_A[i], kin.DH_ALPHA[i]).astype(theta.dtype)


@full_precision
def flange_target(target_pos, target_yaw):
  """Flange pose for a tool-tip pose (tool down, yaw). -> float [4, 4]."""
  r_tip = kin.yaw_rotation(target_yaw)
  r06 = r_tip @ jnp.asarray(kin.R_FLANGE_TIP.T, r_tip.dtype)
  p6 = target_pos - kin.TIP_OFFSET * r06[:, 2]
  t = jnp.zeros((4, 4), r06.dtype).at[:3, :3].set(r06).at[:3, 3].set(p6)
  return t.at[3, 3].set(1.0)


def _branch(t06, s_shoulder, s_wrist, s_elbow):
  """One closed-form branch. Signs are +-1. -> (q float [6], domain violation float [])."""
  r06, p6 = t06[:3, :3], t06[:3, 3]
  o5 = p6 - _D6 * r06[:, 2]
  rad = jnp.sqrt(o5[0] ** 2 + o5[1] ** 2)
  s = _D4 / jnp.maximum(rad, 1e-9)
  viol = jnp.maximum(s - 1.0, 0.0)
  asin_s = jnp.arcsin(jnp.clip(s, -1.0, 1.0))
  phi = jnp.arctan2(o5[1], o5[0])
  q1 = jnp.where(s_shoulder > 0, phi + asin_s, phi + jnp.pi - asin_s)
  c1, s1 = jnp.cos(q1), jnp.sin(q1)

  c5 = (p6[0] * s1 - p6[1] * c1 - _D4) / _D6
  viol = viol + jnp.maximum(jnp.abs(c5) - 1.0, 0.0)
  q5 = s_wrist * jnp.arccos(jnp.clip(c5, -1.0, 1.0))
  s5 = jnp.sin(q5)
  s5 = jnp.where(jnp.abs(s5) < 1e-9, 1e-9, s5)  # wrist singularity: q6 is arbitrary there
  q6 = jnp.arctan2((-r06[0, 1] * s1 + r06[1, 1] * c1) / s5, (r06[0, 0] * s1 - r06[1, 0] * c1) / s5)

  t14 = _inv(_dh(q1, 0)) @ t06 @ _inv(_dh(q5, 4) @ _dh(q6, 5))
  x, y = t14[0, 3], t14[1, 3]
  c3 = (x * x + y * y - _A2 * _A2 - _A3 * _A3) / (2.0 * _A2 * _A3)
  viol = viol + jnp.maximum(jnp.abs(c3) - 1.0, 0.0)
  q3 = s_elbow * jnp.arccos(jnp.clip(c3, -1.0, 1.0))
  q2 = jnp.arctan2(y, x) - jnp.arctan2(_A3 * jnp.sin(q3), _A2 + _A3 * jnp.cos(q3))
  q234 = jnp.arctan2(t14[1, 0], t14[0, 0])
  q4 = q234 - q2 - q3
  return jnp.stack([q1, q2, q3, q4, q5, q6]), viol


_SIGNS = np.array([[a, b, c] for a in (1, -1) for b in (1, -1) for c in (1, -1)], np.float32)


@full_precision
def analytic_branches(target_pos, target_yaw):
  """All 8 closed-form solutions, raw angles. -> (q float [8, 6], domain violation float [8])."""
  t06 = flange_target(target_pos, target_yaw)
  signs = jnp.asarray(_SIGNS, t06.dtype)
  return jax.vmap(lambda s: _branch(t06, s[0], s[1], s[2]))(signs)


def _place_in_limits(q, q_init, wrap):
  """Pick each joint's 2pi-representative; returns (q [6], limit violation [])."""
  lo, hi = jnp.asarray(kin.JOINT_LOWER, q.dtype), jnp.asarray(kin.JOINT_UPPER, q.dtype)
  q1 = jnp.mod(q[0] - lo[0], 2 * jnp.pi) + lo[0]  # in [-3pi/2, pi/2)
  q2 = kin.wrap_angle(q[1])
  rest = q[2:]
  if wrap:  # VIMA: joints 3-6 wrapped into [-pi, pi)
    rest = kin.wrap_angle(rest)
  else:  # nearest representative to q_init, kept within +-2pi
    rest = q_init[2:] + kin.wrap_angle(rest - q_init[2:])
    rest = jnp.where(rest > hi[2:], rest - 2 * jnp.pi, rest)
    rest = jnp.where(rest < lo[2:], rest + 2 * jnp.pi, rest)
  out = jnp.concatenate([jnp.stack([q1, q2]), rest])
  viol = jnp.sum(jnp.maximum(lo - out, 0.0) + jnp.maximum(out - hi, 0.0))
  return jnp.clip(out, lo, hi), viol


def _pose_error(q, target_pos, r_target):
  pos, rot = kin.fk_tool_tip(q)
  return jnp.linalg.norm(pos - target_pos), kin.rotation_error(rot, r_target)


def _dls_step(q, target_pos, r_target, damping):
  """One damped-least-squares step on the 6-D tool-tip error, inside the joint limits."""
  def err(qq):
    pos, rot = kin.fk_tool_tip(qq)
    rot_err = 0.5 * sum(jnp.cross(rot[:, i], r_target[:, i]) for i in range(3))
    return jnp.concatenate([target_pos - pos, rot_err])
  e = err(q)
  jac = -jax.jacfwd(err)(q)
  dq = jnp.linalg.solve(jac.T @ jac + damping * jnp.eye(6, dtype=q.dtype), jac.T @ e)
  lo, hi = jnp.asarray(kin.JOINT_LOWER, q.dtype), jnp.asarray(kin.JOINT_UPPER, q.dtype)
  return jnp.clip(q + dq, lo, hi)


@full_precision
def solve(target_pos, target_yaw, q_init, wrap: bool = True, refine_iters: int = 0,
          damping: float = 1e-6):
  """Joint angles putting the tool tip at `target_pos`, pointing down with yaw `target_yaw`.

  Args:
    target_pos: float [3] tool-tip position (world).
    target_yaw: float [] yaw about +z (the tool-tip frame is Rz(yaw)).
    q_init: float [6] current joints; the valid branch nearest to it is chosen.
    wrap: True wraps joints 3-6 into [-pi, pi) as VIMA does; False takes the 2pi-representative
      nearest to q_init (shorter motions). Static.
    refine_iters: damped-least-squares refinement iterations after the closed form. Static.
    damping: DLS damping.
  Returns:
    (q float [6], ok bool [], err_pos float [] metres, err_rot float [] radians). When no branch
    is valid (unreachable), q is the least-violating branch clipped to the limits and ok is False.
  """
  target_pos = jnp.asarray(target_pos)
  dtype = target_pos.dtype if jnp.issubdtype(target_pos.dtype, jnp.floating) else jnp.float32
  target_pos = target_pos.astype(dtype)
  target_yaw = jnp.asarray(target_yaw, dtype)
  q_init = jnp.asarray(q_init, dtype)
  qs, dom_viol = analytic_branches(target_pos, target_yaw)
  qs, lim_viol = jax.vmap(lambda q: _place_in_limits(q, q_init, wrap))(qs)
  viol = dom_viol + lim_viol
  valid = viol <= 1e-6
  dist = jnp.sum((qs - q_init) ** 2, axis=-1)
  cost = jnp.where(valid, dist, 1e6 + 1e3 * viol + dist)
  best = jnp.argmin(cost)
  q = qs[best]
  r_target = kin.yaw_rotation(target_yaw)
  for _ in range(refine_iters):
    q = _dls_step(q, target_pos, r_target, damping)
  err_pos, err_rot = _pose_error(q, target_pos, r_target)
  ok = valid[best] & (err_pos < OK_POS_TOL) & (err_rot < OK_ROT_TOL)
  return q, ok, err_pos, err_rot


def mink_solve(model, target_pos, target_yaw, q_init, max_iters: int = 200, dt: float = 0.05,
               pos_tol: float = 1e-5, rot_tol: float = 1e-5, wrap: bool = True):
  """Reference IK with mink on the CPU, for one target (tests, debugging).

  `model` is a mujoco.MjModel containing the arm of mjcf/ur5e.xml (joint names unprefixed, the arm
  joints first in qpos). Settings follow the stack probe: lm_damping 1.0, damping 1e-3, daqp.
  Returns (q np [6], converged bool, iterations int).
  """
  import mink  # CPU-only dependency, imported here so the jittable path does not need it

  m = _limited_copy(model)
  ids = [m.joint(n).qposadr[0] for n in kin.JOINT_NAMES]
  config = mink.Configuration(m)
  q0 = config.q.copy()
  q0[ids] = np.asarray(q_init, np.float64)
  config.update(q0)
  task = mink.FrameTask("tool_tip", "site", position_cost=1.0, orientation_cost=1.0,
                        lm_damping=1.0)
  rot = mink.SO3.from_z_radians(float(target_yaw))
  task.set_target(mink.SE3.from_rotation_and_translation(rot, np.asarray(target_pos, np.float64)))
  limits = [mink.ConfigurationLimit(m)]
  converged, it = False, 0
  for it in range(1, max_iters + 1):
    vel = mink.solve_ik(config, [task], dt, solver="daqp", damping=1e-3, limits=limits)
    config.integrate_inplace(vel, dt)
    e = task.compute_error(config)
    if np.linalg.norm(e[:3]) < pos_tol and np.linalg.norm(e[3:]) < rot_tol:
      converged = True
      break
  q = config.q[ids].copy()
  if wrap:
    q[2:] = np.mod(q[2:] + np.pi, 2 * np.pi) - np.pi
  return q, converged, it


def _limited_copy(model):
  """A copy of `model` whose arm joints are limited to the IK ranges (mink reads jnt_limited)."""
  import copy
  m = copy.copy(model)
  for i, n in enumerate(kin.JOINT_NAMES):
    j = m.joint(n).id
    m.jnt_limited[j] = 1
    m.jnt_range[j] = (kin.JOINT_LOWER[i], kin.JOINT_UPPER[i])
  return m
