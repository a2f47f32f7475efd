"""Episode level of the two sweep tasks (spec 7.12 and 7.13): sampling, the rules and the
latched constraint check, shared by `sweep_without_exceeding` and `sweep_without_touching`.

Geometry (zones, lines, 8-point membership, piles, task 13's router): `vimajax.tasks.sweep_geometry`;
the kinematic push model: `vimajax.tasks.sweep_push`; the oracles' push choice:
`vimajax.tasks.sweep_oracle`. Their public names are re-exported here.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from vimajax.assets import encyclopedia as enc
from vimajax.layout import MAX_OBJECTS, SPATULA
from vimajax.tasks import base, placement as pl, prompts
from vimajax.tasks.sweep_geometry import (  # noqa: F401
    BLOCK_HALF, BLOCK_POINTS, BLOCK_REACH, CORNERS, DET_COUNT, DETS, WS_HIGH, WS_LOW, X_14, X_23,
    Y_DIV, Y_LANE, Z_MAX, Box2, all_in_zone, any_in_box, block_points, line_12, line_13,
    phase_13, phase_candidates_13, phase_target_13, points_in_box, quat_rotate, required_count,
    sample_det, sample_pile, zone_12, zone_13, zone_centre_x_12)
from vimajax.tasks.sweep_push import (  # noqa: F401
    BLADE_HALF_THICK, BLADE_HALF_WIDTH, CARRY_SHORT, PUSH_BACKOFF, PUSH_SHORT, checked_push,
    kinematic_push, push_action, push_hits)

# Slots: 0 three-sided rectangle, 1 line (both fixed, visual only), 2-4 swept blocks, 5-7
# distractor blocks (slot active when its index < n). fparams hold the geometry (data, so one
# compiled program serves both tasks): see F_* below. params = (n, det, required count, swap).
MAX_SWEPT = 3
SWEPT = np.arange(2, 2 + MAX_SWEPT)
DISTRACT = np.arange(2 + MAX_SWEPT, 2 + 2 * MAX_SWEPT)
F_LINE_X, F_LINE_HALF_W, F_LINE_HALF_L, F_ZONE_XLO, F_ZONE_XHI, F_ZONE_HALF_Y, F_TARGET_X = range(7)
P_N, P_DET, P_REQUIRED, P_SWAP = range(4)
FLAG_CONSTRAINT = 0  # TaskState.flags slot of the latched constraint violation
SMALL_BLOCK, RECTANGLE, LINE = (base.ids(("small block",))[0], base.ids(("three-sided rectangle",))[0],
                                base.ids(("line",))[0])
RECT_YAW = -np.pi / 2


@dataclasses.dataclass(frozen=True)
class SweepConfig:
  """The Config fields both sweep tasks have; each task's Config adds its own."""
  possible_dragged_obj_texture: tuple[str, ...] = enc.T24  # swept blocks and distractors
  possible_base_obj_texture: tuple[str, ...] = enc.T25  # rectangle and line
  swept_count_probs: tuple[float, float, float] = (0.5, 0.25, 0.25)  # easy, n = 1, 2, 3
  # Deviation: blocks of one pile are kept this far apart (0 = VIMA: independent, overlapping
  # draws, which PyBullet resolves by popping them apart at the first step).
  pile_min_center_dist: float = 0.045
  distractors_clear_of_zone: bool = True  # deviation: no distractor spawns reaching the zone
  oracle_max_steps: int = 8


def prompt_text(episode, template: str) -> str:
  """Host-side prompt string of one episode: the quantifier {det} is substituted."""
  det = int(np.asarray(episode.prompt.words)[0])
  return template.replace("{det}", DETS[det])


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
