"""Planar geometry of the tasks: yaw quaternions, VIMA reference points, footprints (one env).

Positions. Physics reports each object's frame at its bounding-box centre (vimajax/layout.py).
VIMA measures every success radius from its URDF origin, which `ObjectType.origin` locates in that
frame (bowl and pan are off-centre). `ref_xy` turns frame poses into VIMA reference points; goal
targets are stored as reference points. The centre-of-mass offset of bowl/frame in PyBullet (§1.8)
is not reproduced: only fixed base objects have it and they never move.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from vimajax.layout import Layout
from vimajax.tasks.episode import ROT_EPS
from vimajax.tasks.tables import BOXES, EXTENT, HULL_BOXES, ORIGIN


def yaw_of_quat(q) -> jnp.ndarray:
  """Yaw (about +z) of MuJoCo quaternions (w, x, y, z), [..., 4] -> [...]."""
  w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_of_yaw(yaw) -> jnp.ndarray:
  """MuJoCo quaternion (w, x, y, z) of a pure yaw, [...] -> [..., 4]."""
  h = 0.5 * jnp.asarray(yaw, jnp.float32)
  z = jnp.zeros_like(h)
  return jnp.stack([jnp.cos(h), z, z, jnp.sin(h)], -1)


def rot2(yaw, v) -> jnp.ndarray:
  """Rotate 2-D vectors v [..., 2] by yaw [...]."""
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def ref_xy(obj_type, pos, yaw) -> jnp.ndarray:
  """VIMA reference point (URDF origin) xy: type [...], pos [..., 3], yaw [...] -> [..., 2]."""
  return pos[..., :2] + rot2(yaw, jnp.asarray(ORIGIN)[obj_type][..., :2])


def yaw_close(yaw0, yaw1, symmetry) -> jnp.ndarray:
  """§6.1 rotation match: |Δ| mod symmetry, folded, < 15°; symmetry 0 ignores rotation."""
  sym = jnp.where(symmetry > 0, symmetry, 1.0)
  d = jnp.mod(jnp.abs(yaw0 - yaw1), sym)
  d = jnp.minimum(d, sym - d)
  return (symmetry <= 0) | (d < ROT_EPS)


def initial_object_pose(layout: Layout) -> tuple[jnp.ndarray, jnp.ndarray]:
  """The reset pose of every slot: pos [S, 3], quat [S, 4] (w, x, y, z)."""
  return layout.pos, quat_of_yaw(layout.yaw)


def _scaled_boxes(table, obj_type, size):
  """Rows of `table` [T, B, 10] for one object scaled to extents `size` [3]: centres [B, 2],
  half sizes [B, 2], yaws [B] in the object frame (unused rows have half size 0)."""
  b = jnp.asarray(table)[obj_type]
  ext = jnp.asarray(EXTENT)[obj_type]
  scale = jnp.where(ext > 0, size / jnp.where(ext > 0, ext, 1.0), 1.0)[:2]
  return b[:, :2] * scale, b[:, 7:9] * scale, yaw_of_quat(b[:, 3:7])


def collision_radius(obj_type, size) -> jnp.ndarray:
  """Largest xy distance of a hull-box corner from the bbox centre of an object of extents `size`."""
  c, h, yaw = _scaled_boxes(HULL_BOXES, obj_type, size)
  signs = jnp.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])
  corners = c[:, None, :] + rot2(yaw[:, None], signs[None] * h[:, None, :])  # [B, 4, 2]
  r = jnp.linalg.norm(corners, axis=-1) * jnp.all(h > 0, -1)[:, None]
  return jnp.max(r)


def footprint_boxes(obj_type, size):
  """The footprint of one object scaled to `size` [3]: centres [B, 2], half sizes [B, 2], yaws [B]
  in the object frame (unused rows have half size 0)."""
  return _scaled_boxes(BOXES, obj_type, size)


def footprint_contains(obj_type, size, pos, yaw, xy) -> jnp.ndarray:
  """Whether points xy [..., 2] lie in the top-down footprint of an object at (pos [3], yaw)."""
  c, h, by = footprint_boxes(obj_type, size)
  centre = pos[:2] + rot2(yaw, c)  # [B, 2]
  d = xy[..., None, :] - centre  # [..., B, 2]
  local = rot2(-(yaw + by), d)
  inside = jnp.all(jnp.abs(local) <= h, -1) & jnp.all(h > 0, -1)
  return jnp.any(inside, -1)


def footprint_point(key, obj_type, size, pos, yaw) -> jnp.ndarray:
  """A uniform random point [2] of an object's footprint (box chosen by area, then uniform)."""
  c, h, by = footprint_boxes(obj_type, size)
  area = 4.0 * h[:, 0] * h[:, 1]
  u = jax.random.uniform(key, (3,))
  cdf = jnp.cumsum(area) / jnp.maximum(jnp.sum(area), 1e-12)
  i = jnp.minimum(jnp.sum(cdf < u[0]), area.shape[0] - 1)
  uv = (2.0 * u[1:] - 1.0) * h[i]
  local = c[i] + rot2(by[i], uv)
  return jnp.where(jnp.sum(area) > 0, pos[:2] + rot2(yaw, local), pos[:2])
