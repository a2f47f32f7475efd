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
BLOCK_REACH = float(np.linalg.norm(np.abs(BLOCK_POINTS[:, :2]).max(0)))  # sample point xy reach
Z_MAX = 0.3  # zone / line tests also need z < 0.3

# Spec 1.6 push primitive.
PUSH_BACKOFF = 0.02  # start 2 cm behind pose0
PUSH_SHORT = 0.05  # stop 5 cm short of pose1
CARRY_SHORT = PUSH_SHORT - 0.0025 - 0.015  # a carried block stops this far before pose1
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


def phase_candidates_13(xy):
  """Router targets plus alternatives that keep the phase logic (for `choose_push`):
  phase 1 lanes further out, phase 2 straight along the block's own y or a wider lane, phase 3
  points around the rectangle centre. Returns (targets [4, 2], priority = phase [], VIMA's [2])."""
  sgn = jnp.where(xy[1] < 0, -1.0, 1.0)
  ph = phase_13(xy)
  x1 = (X_14 + 0.75) / 2
  c1 = jnp.array([[x1, Y_LANE], [x1, Y_LANE + 0.04], [x1, Y_LANE + 0.08], [x1, Y_LANE + 0.02]])
  ylane = jnp.maximum(jnp.abs(xy[1]), Y_DIV + 0.01)
  c2 = jnp.array([[0.37, Y_LANE], [0.37, 0.0], [0.33, Y_LANE], [0.37, Y_LANE + 0.04]])
  c2 = c2.at[1, 1].set(ylane)
  c3 = jnp.array([[0.39, 0.0], [0.39, -0.05 * 1.0], [0.36, 0.0], [0.42, 0.0]])
  c3 = c3.at[1, 1].set(-0.05 * sgn)
  c = jnp.where(ph == 1, c1, jnp.where(ph == 2, c2, c3))
  c = jnp.where(ph == 3, c, c * jnp.array([1.0, 1.0]) * jnp.stack([jnp.ones(4), sgn * jnp.ones(4)], -1))
  vima = phase_target_13(xy)
  return c.at[0].set(vima), ph.astype(jnp.float32), vima


def _corridor(obj_pos, movable, pose0_xy, pose1_xy):
  d = pose1_xy - pose0_xy
  d = d / jnp.maximum(jnp.linalg.norm(d), 1e-9)
  n = jnp.stack([-d[1], d[0]])
  a = pose0_xy - PUSH_BACKOFF * d
  b = pose1_xy - PUSH_SHORT * d
  length = jnp.maximum((b - a) @ d, 0.0)
  rel = obj_pos[:, :2] - a
  s, lat = rel @ d, rel @ n
  hit = movable & (jnp.abs(lat) < BLADE_HALF_WIDTH + BLOCK_HALF) & (s > -BLOCK_HALF)
  hit &= s < length + BLADE_HALF_THICK + BLOCK_HALF  # beyond the blade's end: untouched
  return d, n, a, length, s, lat, hit


def push_hits(obj_pos, movable, pose0_xy, pose1_xy):
  """bool [S]: blocks the kinematic push model would carry (see `kinematic_push`)."""
  return _corridor(obj_pos, movable, pose0_xy, pose1_xy)[-1]


def kinematic_push(obj_pos, movable, pose0_xy, pose1_xy, num_sub: int = 16):
  """Kinematic push model (tests only, no physics).

  The blade runs straight from pose0 - 0.02 d to pose1 - 0.05 d (1.6). A movable block whose centre
  lies in the swept corridor (|lateral offset| < blade half width + block half size, between the
  blade's start and end) is carried in front of the blade; several carried blocks queue up one
  block length apart in their original order along d. Blocks keep their yaw and never move
  sideways; a carried block does not push blocks outside the blade's corridor.
  Returns the positions at `num_sub` evenly spaced blade positions: [num_sub, S, 3] (last = final).
  """
  d, n, a, length, s, lat, hit = _corridor(obj_pos, movable, pose0_xy, pose1_xy)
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


# ---------------------------------------------------------------------------------------------
# Episode-level sampling, rules and oracles (shared by tasks 12 and 13).
# Slots: 0 three-sided rectangle, 1 line (both fixed, visual only), 2-4 swept blocks, 5-7
# distractor blocks (slot active when its index < n). fparams hold the geometry (data, so one
# compiled program serves both tasks): see F_* below. params = (n, det, required count, swap).

from vimajax.layout import MAX_OBJECTS, SPATULA  # noqa: E402
from vimajax.tasks import base, placement as pl, prompts  # noqa: E402

MAX_SWEPT = 3
SWEPT = np.arange(2, 2 + MAX_SWEPT)
DISTRACT = np.arange(2 + MAX_SWEPT, 2 + 2 * MAX_SWEPT)
F_LINE_X, F_LINE_HALF_W, F_LINE_HALF_L, F_ZONE_XLO, F_ZONE_XHI, F_ZONE_HALF_Y, F_TARGET_X = range(7)
P_N, P_DET, P_REQUIRED, P_SWAP = range(4)
FLAG_CONSTRAINT = 0  # TaskState.flags slot of the latched constraint violation
SMALL_BLOCK, RECTANGLE, LINE = (base.ids(("small block",))[0], base.ids(("three-sided rectangle",))[0],
                                base.ids(("line",))[0])
RECT_YAW = -np.pi / 2


def line_box(episode) -> Box2:
  f = episode.fparams
  return Box2(f[F_LINE_X] - f[F_LINE_HALF_W], f[F_LINE_X] + f[F_LINE_HALF_W], -f[F_LINE_HALF_L],
              f[F_LINE_HALF_L])


def zone_box(episode) -> Box2:
  f = episode.fparams
  return Box2(f[F_ZONE_XLO], f[F_ZONE_XHI], -f[F_ZONE_HALF_Y], f[F_ZONE_HALF_Y])


def sample_sweep(key, cfg, name: str, *, touching: bool) -> base.Episode:
  """Tasks 12 (touching=False) and 13 (touching=True), easy geometry (7.12, 7.13)."""
  dtex, btex = base.tex_ids(cfg.possible_dragged_obj_texture), base.tex_ids(
      cfg.possible_base_obj_texture)
  probs = np.asarray(cfg.swept_count_probs, np.float32)
  if probs.shape != (MAX_SWEPT,) or abs(probs.sum() - 1) > 1e-6:
    raise base.TaskError(f"swept_count_probs must be 3 probabilities for 1-3 blocks, got {probs}")
  rs = base.Stream(key)
  n = 1 + jnp.sum(rs.uniform() > jnp.cumsum(jnp.asarray(probs))[:-1]).astype(jnp.int32)
  det = sample_det(rs, n)
  req = required_count(det, n)
  swept_tex = pl.choice(rs, dtex)
  rect_tex = pl.choice(rs, btex)
  line_tex, ok1 = pl.choice_masked(rs, btex, jnp.asarray(btex) != rect_tex)
  dis_tex, ok2 = pl.choice_masked(rs, dtex, jnp.asarray(dtex) != swept_tex)
  if touching:
    rect_ref, rect_scale = jnp.array([0.39, 0.0]), (1.5, 0.86, 1.0)  # local x 0.3, local y 0.172
    line_len = 0.25 * cfg.constraint_length
    x_c = jnp.float32(0.39 + 0.086 + 0.02)
    zone = zone_13()
    target_x = jnp.float32(0.39)
    spread_d = 0.18
  else:
    lo, hi = cfg.constraint_range
    rect_ref, rect_scale = jnp.array([0.41, 0.0]), (1.35, 1.35, 1.0)
    line_len = 0.25 * 1.35
    x_c = rs.uniform((), 0.41 + (lo - 0.5) * 0.27, 0.41 + (hi - 0.5) * 0.27)
    zone = zone_12(x_c)
    target_x = zone_centre_x_12(x_c)
    spread_d = 0.09
  sc = pl.empty_scene(ee=SPATULA)
  # The rectangle scales about VIMA's origin; the bbox centre sits at -origin * scale from it.
  off = base.rot2(jnp.float32(RECT_YAW), jnp.asarray(base.ORIGIN)[RECTANGLE][:2] * jnp.asarray(
      rect_scale[:2]))
  sc = pl.put(sc, 0, RECTANGLE, jnp.array([0.2, 0.2, 0.0]), rect_tex, True, rect_ref - off,
              RECT_YAW, scaling=rect_scale)
  sc = pl.put(sc, 1, LINE, jnp.array([0.25, 0.04, 0.001]), line_tex, True, jnp.stack([x_c, 0.0]),
              RECT_YAW, scaling=(line_len / 0.25, 1.0, 1.0))
  swap = rs.bernoulli(0.5).astype(jnp.int32)
  corners = jnp.asarray(CORNERS)
  active = jnp.arange(MAX_SWEPT) < n
  sxy = sample_pile(rs, corners[swap], 0.18, MAX_SWEPT, active, cfg.pile_min_center_dist)
  dxy = sample_pile(rs, corners[1 - swap], spread_d, MAX_SWEPT, active, cfg.pile_min_center_dist,
                    keep_out=zone if cfg.distractors_clear_of_zone else None)
  yaws = rs.uniform((2, MAX_SWEPT), 0.0, 2 * jnp.pi)
  bsz = jnp.full((3,), 0.03)
  goals = base.Goals.empty()
  zc = jnp.stack([(zone.x_lo + zone.x_hi) / 2, 0.0, 0.0])
  zh = jnp.stack([(zone.x_hi - zone.x_lo) / 2, zone.y_hi])
  for i in range(MAX_SWEPT):
    sc = pl.put(sc, int(SWEPT[i]), SMALL_BLOCK, bsz, swept_tex, False, sxy[i], yaws[0, i],
                active=active[i])
    sc = pl.put(sc, int(DISTRACT[i]), SMALL_BLOCK, bsz, dis_tex, False, dxy[i], yaws[1, i],
                active=active[i])
    goals = goals.set(i, obj=int(SWEPT[i]), pos=zc, yaw=0.0, valid=active[i])
  goals = goals.replace(kind=goals.kind.at[:MAX_SWEPT].set(base.ZONE),
                        zone_half=goals.zone_half.at[:MAX_SWEPT].set(zh))
  distractor = jnp.zeros((MAX_OBJECTS,), bool).at[DISTRACT].set(active)
  lay = sc.layout()
  spec = prompts.build_spec([det], [
      ("swept_obj", prompts.OBJECT, prompts.object_image(SMALL_BLOCK, lay.size[2], swept_tex,
                                                         scale=7.0)),
      ("bounds", prompts.OBJECT, prompts.object_image(RECTANGLE, lay.size[0], rect_tex)),
      ("constraint", prompts.OBJECT, prompts.object_image(LINE, lay.size[1], line_tex)),
  ])
  fp = (x_c, 0.02, line_len / 2, zone.x_lo, zone.x_hi, zone.y_hi, target_x)
  return base.make_episode(name, key, sc, goals, distractor, 0.0, spec,
                           params=(n, det, req, swap), fparams=fp, ok=ok1 & ok2)


def constraint_check(episode, state, obj_pos, obj_quat):
  """Latch "constraint violated" when any active swept block has a sample point inside the line's
  rectangle (7.12). Pure; the rollout calls it every 25 physics steps during a push and settle."""
  act = episode.layout.active[SWEPT]
  hit = jnp.any(any_in_box(obj_pos[SWEPT], obj_quat[SWEPT], line_box(episode)) & act)
  return state.replace(flags=state.flags.at[FLAG_CONSTRAINT].set(state.flags[FLAG_CONSTRAINT] | hit))


def evaluate(episode, state, obj_pos, obj_quat, include_oracle_goals=False):
  """Sweep success/failure after a step, in the order of 7.12 (constraint, distractor in zone,
  exact count -> success, over count, pending block outside the workspace). The constraint is
  also tested on the settled pose. Policy A over the zone goals; removed goals stay removed."""
  state = constraint_check(episode, state, obj_pos, obj_quat)
  g = episode.goals
  zone = zone_box(episode)
  in_zone = all_in_zone(obj_pos[g.obj], obj_quat[g.obj], zone)
  state = base.update_policy_a(state, g, in_zone, base.testable(state, g, include_oracle_goals))
  state = state.replace(num_steps=state.num_steps + 1)
  dis = episode.distractor & episode.layout.active
  dis_in = jnp.any(any_in_box(obj_pos, obj_quat, zone) & dis)
  violated = state.flags[FLAG_CONSTRAINT]
  req = episode.params[P_REQUIRED]
  count = state.n_removed
  bad = violated | dis_in
  success = ~bad & (count == req)
  failure = bad | (count > req)
  ref, _ = base.object_ref(episode, obj_pos, obj_quat)
  out = base.pending_out_of_workspace(episode, state.remaining, ref, first_only=False)
  return state, success, failure | (~success & out)


def first_pending_block(episode, state):
  """Slot of the block of the first pending goal (the oracle's `goals[0]`)."""
  g = episode.goals
  i = jnp.where(jnp.any(state.remaining), jnp.argmax(state.remaining), 0)
  return g.obj[i]


def push_is_clean(episode, obj_pos, obj_quat, slot, target, pending_slots, num_sub: int = 4):
  """Whether pushing block `slot` to `target` keeps every rule, as the kinematic push model
  predicts: it carries no other pending swept block (`pending_slots` bool [S]; carried blocks
  would later enter the zone together), no swept block meets the line, no distractor reaches the
  zone and no other swept block ends entirely in the zone. bool []."""
  movable = episode.layout.active & ~episode.layout.fixed
  hits = push_hits(obj_pos, movable, obj_pos[slot, :2], target)
  slots = jnp.arange(movable.shape[0])
  carries = jnp.any(hits & pending_slots & (slots != slot))
  traj = kinematic_push(obj_pos, movable, obj_pos[slot, :2], target, num_sub)  # [T, S, 3]
  act = episode.layout.active
  line = line_box(episode)
  zone = zone_box(episode)
  q = jnp.broadcast_to(obj_quat, traj.shape[:2] + (4,))
  line_hit = jnp.any(any_in_box(traj[:, SWEPT], q[:, SWEPT], line) & act[SWEPT])
  final, qf = traj[-1], obj_quat
  dis = episode.distractor & act
  dis_in = jnp.any(any_in_box(final, qf, zone) & dis)
  was_in = all_in_zone(obj_pos[SWEPT], qf[SWEPT], zone)
  now_in = all_in_zone(final[SWEPT], qf[SWEPT], zone)
  extra = jnp.any(now_in & ~was_in & act[SWEPT] & (jnp.asarray(SWEPT) != slot))
  return ~(carries | line_hit | dis_in | extra)


def choose_push(episode, state, obj_pos, obj_quat, candidates_fn, avoid_collateral: bool):
  """The block the oracle pushes and its push target.

  candidates_fn: block xy [2] -> (targets [K, 2], priority [], VIMA's push target [2]).
  Without `avoid_collateral` this is VIMA's oracle: the first pending goal's block to its target.
  With it (deviation), blocks are ranked by priority (higher first; e.g. the router's phase, so a
  block on its way is finished first) and then goal order, and the first (block, target) whose
  push `push_is_clean` is taken; if none is clean, VIMA's choice. Returns (slot [], target [2]).
  """
  g = episode.goals
  first = first_pending_block(episode, state)
  if not avoid_collateral:
    return first, candidates_fn(obj_pos[first, :2])[2]

  pending_slots = jnp.zeros(episode.layout.active.shape, bool).at[g.obj].max(state.remaining)

  def per_goal(i):
    s = g.obj[i]
    targets, prio, _ = candidates_fn(obj_pos[s, :2])
    clean = jax.vmap(lambda t: push_is_clean(episode, obj_pos, obj_quat, s, t,
                                                             pending_slots))(targets)
    return targets, prio, clean

  targets, prio, clean = jax.vmap(per_goal)(jnp.arange(g.obj.shape[0]))  # [G,K,2], [G], [G,K]
  usable = clean & state.remaining[:, None]
  num_g = g.obj.shape[0]
  score = jnp.where(jnp.any(usable, -1), prio * num_g - jnp.arange(num_g), -jnp.inf)
  gi = jnp.argmax(score)
  ki = jnp.argmax(usable[gi])
  found = jnp.any(usable)
  slot = jnp.where(found, g.obj[gi], first)
  fallback = candidates_fn(obj_pos[first, :2])[2]
  return slot, jnp.where(found, targets[gi, ki], fallback)


def to_action(start_xy, target_xy) -> base.Action:
  return base.clip_action(base.Action(*push_action(start_xy, target_xy)))


def rollout_push(task, key, episode, max_steps: int, num_sub: int = 16):
  """TEST TOOL: oracle + `kinematic_push` on ONE env, with `constraint_check` at `num_sub` blade
  positions per push (standing in for the every-25-physics-steps check). Same outputs as
  `kinematic.rollout`."""
  pos, quat = base.initial_object_pose(episode.layout)
  movable = episode.layout.active & ~episode.layout.fixed
  state = task.init_state(episode)
  state, _, _ = task.evaluate(episode, state, pos, quat, True)

  def body(carry, k):
    pos, quat, state, done, succ, fail, steps = carry
    a = task.oracle(k, episode, state, pos, quat)
    traj = kinematic_push(pos, movable, a.pose0_position, a.pose1_position, num_sub)
    nstate = jax.lax.fori_loop(0, num_sub, lambda j, s: task.module.constraint_check(
        episode, s, traj[j], quat), state)
    npos = traj[-1]
    nstate, s, f = task.evaluate(episode, nstate, npos, quat, True)
    keep = lambda old, new: jax.tree.map(lambda o, n: jnp.where(done, o, n), old, new)
    return (keep(pos, npos), quat, keep(state, nstate), done | s | f, jnp.where(done, succ, s),
            jnp.where(done, fail, f), steps + (~done).astype(jnp.int32)), None

  init = (pos, quat, state, jnp.asarray(False), jnp.asarray(False), jnp.asarray(False),
          jnp.zeros((), jnp.int32))
  (pos, quat, state, _, succ, fail, steps), _ = jax.lax.scan(
      body, init, jax.random.split(key, max_steps))
  return dict(success=succ, failure=fail, steps=steps, obj_pos=pos, obj_quat=quat, state=state)
