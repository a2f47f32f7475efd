"""Shared geometry and rules of the two sweep tasks (spec 7.12 and 7.13).

Both tasks push small blocks with the spatula into the zone of a three-sided rectangle while a line
(visual only, no collision) must not be crossed / touched. This module holds what the two share:
the 8-point zone / line membership test, the latched constraint check, the pile sampler, the push
oracles (straight push for 12, the phase router for 13) and a kinematic push model used by tests.

Geometry is held in a `SweepGeometry` of Python floats (static), built per task by
`geometry_12(x_c)` / `geometry_13()`; only the line centre of task 12 is random, so the episode
stores it as a traced scalar and the geometry is rebuilt from it inside the trace.

Frames: world xy; blocks carry MuJoCo (w, x, y, z) quaternions as the simulator does.
"""
from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

# Spec 7.12 "Zone membership": 8 sample points per small block, each coordinate in
# {-0.015, +0.005} (grid from -size/2 with step 0.02: deliberately off-centre).
BLOCK_POINTS = np.array(list(itertools.product((-0.015, 0.005), repeat=3)), np.float32)  # [8, 3]
BLOCK_HALF = 0.015
Z_MAX = 0.3  # zone / line tests also need z < 0.3

# Spec 1.6 push primitive.
PUSH_BACKOFF = 0.02  # start 2 cm behind pose0
PUSH_SHORT = 0.05  # stop 5 cm short of pose1
BLADE_HALF_WIDTH = 0.025  # 5 cm blade
BLADE_HALF_THICK = 0.0025

# Birth corners of the two piles (7.12); one is assigned to the swept blocks, one to distractors.
CORNERS = np.array([[0.57, -0.22], [0.58, 0.03]], np.float32)
WS_LOW = np.array([0.25, -0.5], np.float32)
WS_HIGH = np.array([0.75, 0.5], np.float32)

# Quantifiers of the prompt's {det}: any (1), one (1), two (2), three (3), all (n).
DETS = ("any", "one", "two", "three", "all")
DET_COUNT = np.array([1, 1, 2, 3, 0], np.int32)  # 0 = "all" -> n


@struct.dataclass
class Box2:
  """An axis-aligned open rectangle (strict inequalities), world xy."""
  x_lo: jnp.ndarray
  x_hi: jnp.ndarray
  y_lo: jnp.ndarray
  y_hi: jnp.ndarray


def zone_12(x_c) -> Box2:
  """Goal zone of task 12: x in (x_c + 0.035, 0.56), y in (-0.135, 0.135)."""
  return Box2(x_c + 0.035, jnp.asarray(0.56, jnp.float32), jnp.float32(-0.135),
              jnp.float32(0.135))


def line_12(x_c) -> Box2:
  """Line of task 12: centre (x_c, 0), 0.04 across x, 0.3375 along y."""
  return Box2(x_c - 0.02, x_c + 0.02, jnp.float32(-0.16875), jnp.float32(0.16875))


def zone_13() -> Box2:
  """Goal zone of task 13: the rectangle's inside, x in (0.304, 0.476), y in (-0.15, 0.15)."""
  return Box2(jnp.float32(0.304), jnp.float32(0.476), jnp.float32(-0.15), jnp.float32(0.15))


def line_13() -> Box2:
  """Line of task 13: centre (0.496, 0), 0.04 across x, 0.1875 along y."""
  return Box2(jnp.float32(0.476), jnp.float32(0.516), jnp.float32(-0.09375),
              jnp.float32(0.09375))


def zone_centre_x_12(x_c):
  """Internal zone centre x of task 12 (its oracle's push target): ((x_c+0.02)+0.545)/2+0.015."""
  return ((x_c + 0.02) + 0.545) / 2 + 0.015


def quat_rotate(q, v):
  """Rotate v [..., 3] by MuJoCo quaternion q [..., 4] (w, x, y, z)."""
  w, u = q[..., :1], q[..., 1:]
  t = 2.0 * jnp.cross(u, v)
  return v + w * t + jnp.cross(u, t)


def block_points(pos, quat):
  """World sample points of blocks: pos [..., 3], quat [..., 4] -> [..., 8, 3]."""
  pts = jnp.asarray(BLOCK_POINTS)
  return pos[..., None, :] + quat_rotate(quat[..., None, :], pts)


def points_in_box(points, box: Box2):
  """[..., 3] -> bool [...]: strictly inside the rectangle and below Z_MAX."""
  x, y, z = points[..., 0], points[..., 1], points[..., 2]
  return (x > box.x_lo) & (x < box.x_hi) & (y > box.y_lo) & (y < box.y_hi) & (z < Z_MAX)


def all_in_zone(pos, quat, box: Box2):
  """Block entirely in the zone: all 8 points inside. pos [N, 3], quat [N, 4] -> bool [N]."""
  return points_in_box(block_points(pos, quat), box).all(-1)


def any_in_box(pos, quat, box: Box2):
  """Any of a block's 8 points inside. pos [N, 3], quat [N, 4] -> bool [N]."""
  return points_in_box(block_points(pos, quat), box).any(-1)


def required_count(det, n):
  """Blocks the prompt asks for: det int32 [] index into DETS, n int32 [] swept blocks."""
  c = jnp.asarray(DET_COUNT)[det]
  return jnp.where(c == 0, n, c)


def sample_det(key, n):
  """Uniform among the quantifiers whose count <= n, plus "all" (7.12). -> int32 []."""
  ok = (jnp.asarray(DET_COUNT) <= n)  # "all" has count 0, always allowed
  return jax.random.choice(key, len(DETS), p=ok / ok.sum())


def sample_pile(key, corner, spread, num: int, active, min_dist: float, tries: int = 16):
  """Block centres of one pile: corner + U[0, spread)^2, kept inside the workspace.

  The spec redraws a pile whose block leaves the workspace; since blocks are independent this is
  the same as drawing each coordinate uniformly from the part of [corner, corner + spread) inside
  the workspace. `min_dist` > 0 adds a per-block rejection (up to `tries` draws) against earlier
  blocks of the same pile (a deviation, see the task docstrings). Returns xy [num, 2].
  """
  hi = jnp.minimum(corner + spread, jnp.asarray(WS_HIGH))
  keys = jax.random.split(key, num)

  def body(placed, i):
    cand = jax.random.uniform(keys[i], (tries, 2), minval=corner, maxval=hi)
    d = jnp.linalg.norm(cand[:, None, :] - placed[None, :, :], axis=-1)  # [tries, num]
    mask = (jnp.arange(num) < i) & active
    ok = jnp.where(mask[None, :], d >= min_dist, True).all(-1)
    pick = jnp.where(ok.any(), jnp.argmax(ok), 0)
    placed = placed.at[i].set(cand[pick])
    return placed, None

  placed, _ = jax.lax.scan(body, jnp.full((num, 2), 10.0), jnp.arange(num))
  return placed


def push_action(start_xy, target_xy):
  """Oracle push from the block centre to the target, identity rotations (xyzw)."""
  ident = jnp.array([0.0, 0.0, 0.0, 1.0], jnp.float32)
  clip = lambda p: jnp.clip(p, jnp.asarray(WS_LOW), jnp.asarray(WS_HIGH))
  return clip(start_xy), ident, clip(target_xy), ident


# Task 13 phase router (7.13, easy numbers).
Y_DIV = 0.09375 + 0.05
Y_LANE = Y_DIV + 0.05
X_14 = 0.496
X_23 = 0.476 - 0.02


def phase_13(xy):
  """Phase (1, 2, 3) of a block centre xy [2] for the task 13 router."""
  x, y = xy[0], xy[1]
  return jnp.where((jnp.abs(y) < Y_DIV) & (x > X_14), 1,
                   jnp.where((jnp.abs(y) >= Y_DIV) & (x > X_23), 2, 3))


def phase_target_13(xy):
  """Push target of the phase router for a block centre xy [2] -> [2]."""
  lane = jnp.where(xy[1] < 0, -Y_LANE, Y_LANE)
  ph = phase_13(xy)
  t1 = jnp.stack([(X_14 + 0.75) / 2, lane])
  t2 = jnp.stack([jnp.float32(0.39 - 0.02), lane])
  t3 = jnp.array([0.39, 0.0], jnp.float32)
  return jnp.where(ph == 1, t1, jnp.where(ph == 2, t2, t3))


def kinematic_push(obj_pos, movable, pose0_xy, pose1_xy, num_sub: int = 16):
  """Kinematic push model (tests only, no physics).

  The blade runs straight from pose0 - 0.02 d to pose1 - 0.05 d (1.6). A movable block whose centre
  lies in the swept corridor (|lateral offset| < blade half width + block half size, ahead of the
  blade start) is carried in front of the blade; several carried blocks queue up one block length
  apart in their original order along d. Blocks keep their yaw and never move sideways.
  Returns the positions at `num_sub` evenly spaced blade positions: [num_sub, S, 3] (last = final).
  """
  d = pose1_xy - pose0_xy
  d = d / jnp.maximum(jnp.linalg.norm(d), 1e-9)
  n = jnp.stack([-d[1], d[0]])
  a = pose0_xy - PUSH_BACKOFF * d
  b = pose1_xy - PUSH_SHORT * d
  length = jnp.maximum((b - a) @ d, 0.0)
  rel = obj_pos[:, :2] - a
  s, lat = rel @ d, rel @ n
  hit = movable & (jnp.abs(lat) < BLADE_HALF_WIDTH + BLOCK_HALF) & (s > -BLOCK_HALF)
  front = BLADE_HALF_THICK + BLOCK_HALF
  order = jnp.where(hit, s, jnp.inf)
  rank = (order[None, :] < order[:, None]).sum(-1)  # how many carried blocks are behind
  offset = front + 2 * BLOCK_HALF * rank

  def at(t):
    blade = t * length
    new_s = jnp.where(hit, jnp.maximum(s, blade + offset), s)
    xy = a + new_s[:, None] * d + lat[:, None] * n
    return obj_pos.at[:, :2].set(xy)

  ts = (jnp.arange(num_sub) + 1.0) / num_sub
  return jax.vmap(at)(ts)
