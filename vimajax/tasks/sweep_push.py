"""Kinematic model of the spatula push (spec 1.6), used by the sweep oracles and tests.

No physics: blocks in the blade's swept corridor are carried in front of it; see `kinematic_push`.
Positions are world xyz, quaternions MuJoCo (w, x, y, z); slot arrays are [S, ...].
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from vimajax.tasks.sweep_geometry import BLOCK_HALF, WS_HIGH, WS_LOW, quat_rotate

PUSH_BACKOFF = 0.02  # start 2 cm behind pose0
PUSH_SHORT = 0.05  # stop 5 cm short of pose1
CARRY_SHORT = PUSH_SHORT - 0.0025 - 0.015  # a carried block stops this far before pose1
BLADE_HALF_WIDTH = 0.025  # 5 cm blade
BLADE_HALF_THICK = 0.0025


def push_action(start_xy, target_xy):
  """Oracle push from the block centre to the target, identity rotations (xyzw)."""
  ident = jnp.array([0.0, 0.0, 0.0, 1.0], jnp.float32)
  clip = lambda p: jnp.clip(p, jnp.asarray(WS_LOW), jnp.asarray(WS_HIGH))
  return clip(start_xy), ident, clip(target_xy), ident


def push_direction(pose0_xy, pose1_xy):
  """Unit xy direction [2] of the push from pose0 to pose1."""
  d = pose1_xy - pose0_xy
  return d / jnp.maximum(jnp.linalg.norm(d), 1e-9)


def footprint_reach(obj_quat, direction):
  """Half extent [S] of each block's square footprint along `direction` [2] (unit, world xy):
  BLOCK_HALF * (|cos| + |sin|) of its yaw relative to it, 1.5 cm unturned, 2.12 cm at 45 deg
  (the same across the push, the footprint being square). obj_quat [S, 4] (w, x, y, z)."""
  axes = quat_rotate(obj_quat[:, None, :], jnp.eye(3, dtype=jnp.float32)[:2])  # [S, 2, 3]
  return BLOCK_HALF * jnp.abs(axes[..., :2] @ direction).sum(-1)


def _corridor(obj_pos, movable, pose0_xy, pose1_xy, reach=BLOCK_HALF):
  d = push_direction(pose0_xy, pose1_xy)
  n = jnp.stack([-d[1], d[0]])
  a = pose0_xy - PUSH_BACKOFF * d
  b = pose1_xy - PUSH_SHORT * d
  length = jnp.maximum((b - a) @ d, 0.0)
  rel = obj_pos[:, :2] - a
  s, lat = rel @ d, rel @ n
  hit = movable & (jnp.abs(lat) < BLADE_HALF_WIDTH + reach) & (s > -reach)
  hit &= s < length + BLADE_HALF_THICK + reach  # beyond the blade's end: untouched
  return d, n, a, length, s, lat, hit


def push_hits(obj_pos, movable, pose0_xy, pose1_xy, reach=BLOCK_HALF):
  """bool [S]: blocks the kinematic push model would carry (see `kinematic_push`); `reach`
  (scalar or [S]) is each block's half extent across the push (default: unturned)."""
  return _corridor(obj_pos, movable, pose0_xy, pose1_xy, reach)[-1]


def kinematic_push(obj_pos, movable, pose0_xy, pose1_xy, num_sub: int = 16, reach=BLOCK_HALF):
  """Kinematic push model (tests only, no physics).

  The blade runs straight from pose0 - 0.02 d to pose1 - 0.05 d (1.6). A movable block whose centre
  lies in the swept corridor (|lateral offset| < blade half width + block half size, between the
  blade's start and end) is carried in front of the blade; several carried blocks queue up one
  block length apart in their original order along d. Blocks keep their yaw and never move
  sideways; a carried block does not push blocks outside the blade's corridor. `reach` (scalar
  or [S], default unturned BLOCK_HALF) is each block's half extent across the push in the
  corridor test (`footprint_reach` for turned blocks).
  Returns the positions at `num_sub` evenly spaced blade positions: [num_sub, S, 3] (last = final).
  """
  d, n, a, length, s, lat, hit = _corridor(obj_pos, movable, pose0_xy, pose1_xy, reach)
  front = BLADE_HALF_THICK + BLOCK_HALF
  order = jnp.where(hit, s, jnp.inf)
  rank = (order[None, :] < order[:, None]).sum(-1)  # how many carried blocks are behind
  offset = front + 2 * BLOCK_HALF * rank

  def at(t):
    blade = t * length
    new_s = jnp.where(hit, jnp.maximum(s, blade + offset), s)
    xy = a + new_s[:, None] * d + lat[:, None] * n
    return obj_pos.at[:, :2].set(jnp.where(hit[:, None], xy, obj_pos[:, :2]))

  ts = (jnp.arange(num_sub) + 1.0) / num_sub
  return jax.vmap(at)(ts)


def checked_push(obj_pos, obj_quat, movable, pose0_xy, pose1_xy, state, check,
                 num_sub: int = 16):
  """`kinematic_push` with an in-motion check at every blade position, standing in for the
  rollout's every-25-physics-steps check. check(state, pos [S, 3], quat [S, 4]) -> state.
  Returns (final obj_pos [S, 3], state)."""
  traj = kinematic_push(obj_pos, movable, pose0_xy, pose1_xy, num_sub)
  state = jax.lax.fori_loop(0, num_sub, lambda j, s: check(s, traj[j], obj_quat), state)
  return traj[-1], state


END_BACKOFF = 0.006  # the blade backs off this far along -d after a push, before it lifts


def blade_footprint_gap(blade_xy, blade_dir, block_xy, block_quat, num_u: int = 11):
  """Least xy gap [] between the blade (a 5 cm segment across the push direction `blade_dir` [2],
  centred on blade_xy [2], minus its half thickness) and one block's turned square footprint
  (centre block_xy [2], MuJoCo quaternion block_quat [4]). < 0: the blade is over the block."""
  across = jnp.stack([-blade_dir[1], blade_dir[0]])
  pts = blade_xy + jnp.linspace(-BLADE_HALF_WIDTH, BLADE_HALF_WIDTH, num_u)[:, None] * across
  axes = quat_rotate(block_quat[None, :], jnp.eye(3, dtype=jnp.float32)[:2])[:, :2]  # [2, 2]
  axes = axes / jnp.maximum(jnp.linalg.norm(axes, axis=-1, keepdims=True), 1e-9)
  q = jnp.abs((pts - block_xy) @ axes.T) - BLOCK_HALF  # [U, 2] beyond each face
  dist = jnp.linalg.norm(jnp.maximum(q, 0.0), axis=-1) + jnp.minimum(q.max(-1), 0.0)
  return dist.min() - BLADE_HALF_THICK


def blade_traverse_gap(block_xy, block_quat, prev_dir, pose0_xy, pose1_xy, num_t: int = 24):
  """Least xy gap [] between the blade and one block while the blade moves from where a push of
  that block along prev_dir [2] left it (its face END_BACKOFF behind the block's turned footprint,
  across prev_dir) to the start of the push pose0 -> pose1 (PUSH_BACKOFF behind pose0, face
  across it): centre and yaw linear in between (the primitive's joint blend, approximated), the
  yaw turned the shorter way (the blade is symmetric). The move is made at the retreat height,
  ~3 cm over the blocks; < 0 means the blade passes over the block in xy."""
  d = push_direction(pose0_xy, pose1_xy)
  behind = footprint_reach(block_quat[None], prev_dir)[0] + BLADE_HALF_THICK + END_BACKOFF
  c0, c1 = block_xy - behind * prev_dir, pose0_xy - PUSH_BACKOFF * d
  a0, a1 = jnp.arctan2(prev_dir[1], prev_dir[0]), jnp.arctan2(d[1], d[0])
  turn = jnp.mod(a1 - a0 + jnp.pi / 2, jnp.pi) - jnp.pi / 2

  def gap(t):
    a = a0 + t * turn
    return blade_footprint_gap(c0 + t * (c1 - c0), jnp.stack([jnp.cos(a), jnp.sin(a)]), block_xy,
                               block_quat)

  return jax.vmap(gap)(jnp.linspace(0.0, 1.0, num_t)).min()
