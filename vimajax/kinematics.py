"""Forward kinematics of the UR5 in `mjcf/ur5e.xml`, in plain JAX.

The arm follows the published UR5 DH parameters; the world frame is the UR (DH) base frame (spec
§1.3: VIMA's URDF turns base_link by pi about z, which makes the two coincide). Joint angles are the
real robot's (and VIMA's): `HOME` = pi*(-1, -0.5, 0.5, -0.5, -0.5, 0).

Frames:
* flange (`tool0` site): DH frame 6, z out of the flange along the tool axis.
* tool tip (`tool_tip` site): 0.12 m beyond the flange along the tool axis, with VIMA's convention:
  identity rotation = tool straight down, and a yaw-only rotation Rz(yaw) turns the tool about the
  vertical. Its x axis is the tool's yaw axis; the tool axis is the site's -z. At `HOME` the tool tip
  sits at (0.4869, 0.1092, 0.3119) with identity rotation (yaw 0).

Every function works on one configuration (`q` float [6]); vmap for batches.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from vimajax.numerics import full_precision

# Published UR5 DH parameters (metres, radians).
DH_D = np.array([0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823])
DH_A = np.array([0.0, -0.425, -0.39225, 0.0, 0.0, 0.0])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])

TIP_OFFSET = 0.12  # tool tip beyond the flange along the tool axis (spec §1.3)
# Rotation of the tool-tip frame in the flange frame (DH frame 6): tip x = -y6, tip y = -x6,
# tip z = -z6, so that the tip frame is the identity at HOME.
R_FLANGE_TIP = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])

HOME = np.pi * np.array([-1.0, -0.5, 0.5, -0.5, -0.5, 0.0])
# VIMA's IK limits (spec §1.3); its +-17 rad on joints 3-6 are +-2pi here (the MJCF ranges).
JOINT_LOWER = np.array([-1.5 * np.pi, -2.3562, -2 * np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi])
JOINT_UPPER = np.array([-0.5 * np.pi, 0.0, 2 * np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi])
JOINT_NAMES = ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")


def dh_transform(theta, d, a, alpha):
  """Standard DH link transform Rz(theta) Tz(d) Tx(a) Rx(alpha). Scalars -> float [4, 4]."""
  ct, st = jnp.cos(theta), jnp.sin(theta)
  ca, sa = jnp.cos(alpha), jnp.sin(alpha)
  zero, one = jnp.zeros_like(ct), jnp.ones_like(ct)
  return jnp.stack([
      jnp.stack([ct, -st * ca, st * sa, a * ct]),
      jnp.stack([st, ct * ca, -ct * sa, a * st]),
      jnp.stack([zero, sa * one, ca * one, d * one]),
      jnp.stack([zero, zero, zero, one]),
  ])


@full_precision
def fk_frames(q):
  """All DH frames. q: float [6] -> float [7, 4, 4] (frame 0 = base/world ... frame 6 = flange)."""
  frames = [jnp.eye(4, dtype=q.dtype)]
  for i in range(6):
    t = dh_transform(q[i], DH_D[i], DH_A[i], DH_ALPHA[i]).astype(q.dtype)
    frames.append(frames[-1] @ t)
  return jnp.stack(frames)


@full_precision
def fk_flange(q):
  """Flange (tool0) pose. q: float [6] -> (pos float [3], rot float [3, 3])."""
  t = fk_frames(q)[-1]
  return t[:3, 3], t[:3, :3]


@full_precision
def fk_tool_tip(q):
  """Tool-tip pose, the IK target. q: float [6] -> (pos float [3], rot float [3, 3])."""
  p6, r6 = fk_flange(q)
  pos = p6 + TIP_OFFSET * r6[:, 2]
  return pos, r6 @ jnp.asarray(R_FLANGE_TIP, q.dtype)


def yaw_rotation(yaw):
  """Rz(yaw): the tool-tip rotation for the tool pointing down with that yaw. [] -> [3, 3]."""
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  zero, one = jnp.zeros_like(c), jnp.ones_like(c)
  return jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]),
                    jnp.stack([zero, zero, one])])


def quat_xyzw_to_yaw(quat):
  """Yaw about +z of a VIMA (x, y, z, w) quaternion (not necessarily unit). [4] -> []."""
  x, y, z, w = quat[0], quat[1], quat[2], quat[3]
  return jnp.arctan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


@full_precision
def rotation_error(rot, rot_target):
  """Angle (radians) between two rotations. [3, 3], [3, 3] -> []."""
  rel = rot.T @ rot_target
  cos = (jnp.trace(rel) - 1.0) / 2.0
  sin = 0.5 * jnp.linalg.norm(jnp.stack([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0],
                                         rel[1, 0] - rel[0, 1]]))
  return jnp.arctan2(sin, cos)  # accurate near 0, unlike arccos in float32


def wrap_angle(x):
  """Wrap into [-pi, pi)."""
  return jnp.mod(x + jnp.pi, 2 * jnp.pi) - jnp.pi
