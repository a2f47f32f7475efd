"""Geometry of the two sweep tasks (spec 7.12 and 7.13): zones, lines and block membership.

Both tasks push small blocks with the spatula into the zone of a three-sided rectangle while a line
(visual only, no collision) must not be crossed / touched. This module holds the static geometry:
the 8-point zone / line membership test, the quantifier draw, the pile sampler and the phase router
of task 13. The push model is `vimajax.tasks.sweep_push`, the episode level `vimajax.tasks.sweeps`.

Geometry is built per task by `zone_12(x_c)` / `zone_13()` (and the lines); only the line centre
of task 12 is random, so the episode stores it as a traced scalar and the geometry is rebuilt from
it inside the trace.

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
BLOCK_REACH = float(np.linalg.norm(np.abs(BLOCK_POINTS[:, :2]).max(0)))  # sample point xy reach
Z_MAX = 0.3  # zone / line tests also need z < 0.3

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


def grow(box: Box2, margin) -> Box2:
  """The rectangle grown by `margin` on every side."""
  return Box2(box.x_lo - margin, box.x_hi + margin, box.y_lo - margin, box.y_hi + margin)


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


def sample_det(rs, n):
  """Uniform among the quantifiers whose count <= n, plus "all" (7.12). rs: a base.Stream.
  -> int32 []."""
  ok = (jnp.asarray(DET_COUNT) <= n)  # "all" has count 0, always allowed
  g = rs.gumbel((len(DETS),))
  return jnp.argmax(jnp.where(ok, g, -jnp.inf)).astype(jnp.int32)


def sample_pile(rs, corner, spread, num: int, active, min_dist: float, tries: int = 16,
                keep_out=None):
  """Block centres of one pile: corner + U[0, spread)^2, kept inside the workspace.

  The spec redraws a pile whose block leaves the workspace; since blocks are independent this is
  the same as drawing each coordinate uniformly from the part of [corner, corner + spread) inside
  the workspace. `min_dist` > 0 adds a per-block rejection (up to `tries` draws) against earlier
  blocks of the same pile, and `keep_out` (a Box2) rejects centres whose block could reach into it
  (deviations, see the task docstrings). Returns xy [num, 2].
  """
  hi = jnp.minimum(corner + spread, jnp.asarray(WS_HIGH))
  u = rs.uniform((num, tries, 2))

  def body(placed, i):
    cand = corner + (hi - corner) * u[i]
    d = jnp.linalg.norm(cand[:, None, :] - placed[None, :, :], axis=-1)  # [tries, num]
    mask = (jnp.arange(num) < i) & active
    ok = jnp.where(mask[None, :], d >= min_dist, True).all(-1)
    if keep_out is not None:
      r = BLOCK_REACH
      ok &= ~((cand[:, 0] > keep_out.x_lo - r) & (cand[:, 0] < keep_out.x_hi + r)
              & (cand[:, 1] > keep_out.y_lo - r) & (cand[:, 1] < keep_out.y_hi + r))
    pick = jnp.where(ok.any(), jnp.argmax(ok), 0)
    placed = placed.at[i].set(cand[pick])
    return placed, None

  placed, _ = jax.lax.scan(body, jnp.full((num, 2), 10.0), jnp.arange(num))
  return placed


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


# Candidate targets of the task 13 oracle per phase (index 0 is replaced by the router's target).
# Phase 1: (x, y) offsets from (X_1, Y_LANE); phase 2: x, and y offset from Y_LANE (row 1: the
# block's own |y|); phase 3: points in the rectangle. y is mirrored to the block's side.
# Rows 12-15 of each phase turn the blade at most ~70 deg from the push before it (the oracle's
# `prefer`, task 13's `traverse_is_clear`): phase 1 back toward the robot (-x) as it goes out, so
# the phase-2 push along -x turns less than 90 deg; phase 2 out and back; phase 3 diagonally in
# (-x and toward y = 0), 50-65 deg from the phase-2 push along -x.
X_1 = (X_14 + 0.75) / 2
_OFF_1 = ((0, 0), (0, .04), (0, .08), (0, .02), (.04, 0), (.04, .04), (-.03, .04), (0, .06),
          (.04, .08), (-.03, .08), (.08, .04), (.08, 0),
          (-.05, 0), (-.07, .02), (-.05, .04), (-.09, .04))
_X_2 = ((0.37, 0), (0.37, 0), (0.33, 0), (0.37, .04), (0.35, 0), (0.35, .02), (0.33, .04),
        (0.39, 0), (0.39, .04), (0.31, 0), (0.35, .06), (0.37, .02),
        (0.45, .08), (0.47, .12), (0.43, .10), (0.41, .06))
CANDIDATES_13 = (
    np.array([[X_1 + dx, Y_LANE + dy] for dx, dy in _OFF_1], np.float32),
    np.array([[x, Y_LANE + dy] for x, dy in _X_2], np.float32),
    np.array([[0.39, 0.0], [0.39, -0.05], [0.36, 0.0], [0.42, 0.0], [0.35, 0.0], [0.43, 0.0],
              [0.35, -0.05], [0.43, -0.05], [0.35, 0.04], [0.39, 0.04], [0.43, 0.04],
              [0.39, -0.09],
              [0.32, 0.09], [0.33, 0.07], [0.34, 0.05], [0.35, 0.08]], np.float32))


def phase_candidates_13(xy):
  """Router targets plus alternatives that keep the phase logic (for `choose_push`): phase 1
  lanes further out and further along x, phase 2 straight along the block's own y or wider lanes
  and other x, phase 3 points spread over the rectangle (`CANDIDATES_13`: 16 per phase, so that a
  push ending clear of the other blocks exists). Returns (targets [16, 2], priority = phase [],
  VIMA's [2])."""
  sgn = jnp.where(xy[1] < 0, -1.0, 1.0)
  ph = phase_13(xy)
  c1, c2, c3 = (jnp.asarray(c) for c in CANDIDATES_13)
  c2 = c2.at[1, 1].set(jnp.maximum(jnp.abs(xy[1]), Y_DIV + 0.01))
  c = jnp.where(ph == 1, c1, jnp.where(ph == 2, c2, c3))
  c = c.at[:, 1].multiply(sgn)  # to the block's side
  vima = phase_target_13(xy)
  return c.at[0].set(vima), ph.astype(jnp.float32), vima
