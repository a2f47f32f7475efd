"""The fields of a `PrimitiveConfig` taken from a compiled MuJoCo model (host work, at trace time).

`with_model` fills dt, the actuator gains, the velocity feed-forward lead (damping / kp) and the
acceleration feed-forward (arm mass matrix / kp, tool-yaw Jacobian at a mid-workspace pose);
`_arm_inertia` computes the last two once per model (`_INERTIA_CACHE`). Moved out of
`vimajax.primitives`, which re-exports them.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from vimajax import ik
from vimajax import kinematics as kin
from vimajax import scene
from vimajax.motion import PrimitiveConfig


def with_model(cfg: PrimitiveConfig, m, arm_dof) -> PrimitiveConfig:
  """Takes dt, the gains, the velocity feed-forward lead (damping / kp) and the acceleration
  feed-forward (arm mass matrix / kp, tool-yaw Jacobian at a mid-workspace pose) from a compiled
  MuJoCo model (host work, at trace time)."""
  kp = np.asarray(m.actuator_gainprm[:6, 0], np.float64)
  lead = cfg.lead or tuple(float(x) for x in m.dof_damping[arm_dof] / kp)
  accel_ff, yaw_jac = cfg.accel_ff, cfg.yaw_jac
  if not accel_ff:
    mm, jy = _arm_inertia(m, tuple(int(i) for i in arm_dof))
    accel_ff = tuple(float(x) for x in (mm / kp[:, None]).ravel())
    yaw_jac = tuple(float(x) for x in jy)
  return dataclasses.replace(cfg, dt=float(m.opt.timestep), lead=lead, accel_ff=accel_ff,
                             yaw_jac=yaw_jac, kp=tuple(float(x) for x in kp))


_INERTIA_CACHE = {}


def _arm_inertia(m, arm_dof):
  """Arm block of the mass matrix [6, 6] and d(tool yaw)/dq [6] with the tip over (0.5, 0, 0.15)
  (host values, cached per model; also when first called inside a trace)."""
  key = (id(m), arm_dof)
  if key not in _INERTIA_CACHE:
    with jax.ensure_compile_time_eval():
      q, _, _, _ = ik.solve(np.array([0.5, 0.0, 0.15], np.float32), 0.0,
                            np.asarray(scene.HOME_QPOS, np.float32), wrap=False)
      q = np.asarray(q, np.float64)
      jy = np.asarray(jax.jacfwd(_tool_yaw)(jnp.asarray(q, jnp.float32)), np.float64)
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[np.asarray(m.jnt_qposadr)[np.asarray(m.dof_jntid)[list(arm_dof)]]] = q
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    _INERTIA_CACHE[key] = (full[np.ix_(arm_dof, arm_dof)], jy)
  return _INERTIA_CACHE[key]


def _tool_yaw(q):
  _, r = kin.fk_tool_tip(q)
  return jnp.arctan2(r[1, 0], r[0, 0])
