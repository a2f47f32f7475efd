"""What a primitive's controller reads of the world: a `vimajax.motion.Sense` of one env.

`make_sense` builds it from raw arrays (slot poses and sizes, the entity contact matrix, the held
slot, the tool tip); `sense` reads those arrays off one env's `WorldState`. Moved out of
`vimajax.primitives`, which re-exports them.
"""
from __future__ import annotations

import jax.numpy as jnp

from vimajax.motion import Sense


def _half_height(quat, size):
  """World-z half extent of boxes with quat (wxyz) [S, 4] and full size [S, 3]. -> [S]."""
  w, x, y, z = quat[:, 0], quat[:, 1], quat[:, 2], quat[:, 3]
  r2 = jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)
  return 0.5 * jnp.sum(jnp.abs(r2) * size, -1)


def _yaw(quat):
  """Yaw of wxyz quaternions [S, 4] -> [S]."""
  w, x, y, z = quat[:, 0], quat[:, 1], quat[:, 2], quat[:, 3]
  return jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def make_sense(pos, quat, size, active, contacts, held, tip, speed, spin, bad) -> Sense:
  """Sense from raw arrays: slot pos [S, 3], quat [S, 4], size [S, 3], active [S], the
  entity contact matrix [S + 2, S + 2] (0 ground, 1 tool, 2 + i slot i), held slot, tip pos [3],
  max object speed, angular speed of each slot [S], non-finite flag."""
  half = _half_height(quat, size)
  top = jnp.where(active, pos[:, 2] + half, -1.0)
  tip_row = contacts[1]
  slot_hit = tip_row[2:]
  tip_slot = jnp.where(slot_hit.any(), jnp.argmax(slot_hit), -1).astype(jnp.int32)
  h = jnp.maximum(held, 0)
  held_touch = (held >= 0) & contacts[2 + h].at[1].set(False).any()
  tip_z = tip[2]
  held_bottom = jnp.where(held >= 0, pos[h, 2] - half[h], tip_z - 0.005)
  return Sense(tip_z=tip_z, tip_xy=tip[:2], tip_slot=tip_slot, tip_any=tip_row.any(),
               held=jnp.asarray(held, jnp.int32), held_touch=held_touch, held_bottom=held_bottom,
               held_spin=jnp.where(held >= 0, spin[h], 0.0),
               xy=pos[:, :2], top=top, radius=0.5 * jnp.linalg.norm(size[:, :2], axis=-1),
               half_xy=0.5 * size[:, :2], yaw=_yaw(quat),
               speed=speed, bad=bad)


def sense(world, state, contacts=None) -> Sense:
  """Sense of one env; `contacts` [S + 2, S + 2]: a precomputed `world.contacts(state)`."""
  contacts = world.contacts(state) if contacts is None else contacts
  pos, quat = world.object_poses(state)
  d = state.data
  bad = ~(jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel)))
  tip = world.tool_tip_pose(state)[0]
  return make_sense(pos, quat, state.layout.size, state.layout.active, contacts,
                    state.held, tip, world.max_object_speed(state),
                    jnp.linalg.norm(d.qvel[world.ix.slot_dof[:, 3:]], axis=-1), bad)
