"""The sweep oracles' choice of block and push target (spec 7.12, 7.13 and a deviation).

VIMA's oracle pushes the block of the first pending goal. `choose_push(..., avoid_collateral=True)`
instead ranks the pending blocks and candidate targets and takes the first push that the kinematic
push model (`vimajax.tasks.sweep_push`) predicts keeps every rule.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from vimajax.tasks import base
from vimajax.tasks.sweep_geometry import all_in_zone, any_in_box, grow
from vimajax.tasks.sweep_push import (footprint_reach, kinematic_push, push_action, push_direction,
                                      push_hits)
from vimajax.tasks.sweeps import SWEPT, line_box, zone_box


def first_pending_block(episode, state):
  """Slot of the block of the first pending goal (the oracle's `goals[0]`)."""
  g = episode.goals
  i = jnp.where(jnp.any(state.remaining), jnp.argmax(state.remaining), 0)
  return g.obj[i]


def push_is_clean(episode, obj_pos, obj_quat, slot, target, pending_slots, num_sub: int = 4,
                  clearance: float = 0.0, margin: float = 0.0, pending_clearance: float = 0.0):
  """Whether pushing block `slot` to `target` keeps every rule, as the kinematic push model
  predicts: it carries no other pending swept block (`pending_slots` bool [S]; carried blocks
  would later enter the zone together), no swept block meets the line, no distractor reaches the
  zone and no other swept block ends entirely in the zone. With `clearance` > 0 the block must
  also end at least that far (centre to centre, xy) from every other movable object: the model
  does not push blocks with blocks, and in physics a block driven into one already placed shoves
  it on (task 12 lost 1.8% of its episodes to a placed block shoved onto the line). With `margin`
  > 0 the line and the zone (for distractors) are grown by that much in these tests. With
  `pending_clearance` > 0 it must end at least that far from every other pending swept block
  (room for the blade to start the later push of either between them). The model's
  corridor uses each block's turned footprint (`footprint_reach`, up to 2.12 cm across the push
  at 45 deg), not the unturned 1.5 cm: in physics (H100, MJX-Warp, task 13 L4 attempt 935) the
  blade clipped a turned pending block 4.4 cm beside the push line and dragged it onto the line.
  bool []."""
  movable = episode.layout.active & ~episode.layout.fixed
  start = obj_pos[slot, :2]
  reach = footprint_reach(obj_quat, push_direction(start, target))
  hits = push_hits(obj_pos, movable, start, target, reach)
  slots = jnp.arange(movable.shape[0])
  carries = jnp.any(hits & pending_slots & (slots != slot))
  traj = kinematic_push(obj_pos, movable, start, target, num_sub, reach)  # [T, S, 3]
  act = episode.layout.active
  line = grow(line_box(episode), margin)
  zone = zone_box(episode)
  dis_zone = grow(zone, margin)
  q = jnp.broadcast_to(obj_quat, traj.shape[:2] + (4,))
  line_hit = jnp.any(any_in_box(traj[:, SWEPT], q[:, SWEPT], line) & act[SWEPT])
  final, qf = traj[-1], obj_quat
  dis = episode.distractor & act
  dis_in = jnp.any(any_in_box(final, qf, dis_zone) & dis)
  was_in = all_in_zone(obj_pos[SWEPT], qf[SWEPT], zone)
  now_in = all_in_zone(final[SWEPT], qf[SWEPT], zone)
  extra = jnp.any(now_in & ~was_in & act[SWEPT] & (jnp.asarray(SWEPT) != slot))
  gap = jnp.linalg.norm(final[:, :2] - final[slot, :2], axis=-1)
  crowded = jnp.any((gap < clearance) & movable & (slots != slot))
  crowded |= jnp.any((gap < pending_clearance) & pending_slots & (slots != slot))
  return ~(carries | line_hit | dis_in | extra | crowded)


def choose_push(episode, state, obj_pos, obj_quat, candidates_fn, avoid_collateral: bool,
                clearance: float = 0.0, margin: float = 0.0, prefer=None,
                pending_clearance: float = 0.0):
  """The block the oracle pushes and its push target.

  candidates_fn: block xy [2] -> (targets [K, 2], priority [], VIMA's push target [2]).
  Without `avoid_collateral` this is VIMA's oracle: the first pending goal's block to its target.
  With it (deviation), blocks are ranked by priority (higher first; e.g. the router's phase, so a
  block on its way is finished first) and then goal order, and the first (block, target) whose
  push `push_is_clean` (with `clearance`, `margin`, `pending_clearance`) is taken; if none is clean, VIMA's choice.
  prefer(episode, obj_pos, obj_quat, slot, target) -> bool or float [] (optional): a push is
  preferred where it is True or >= 0. Among the clean pushes, blocks with a preferred one come
  first; the block taken takes its first target of the highest preference (bool: its first
  preferred one, else its first clean one; task 13: fewest ways the blade's move to the start can
  pass over the block it has just pushed).
  Returns (slot [], target [2]).
  """
  g = episode.goals
  first = first_pending_block(episode, state)
  if not avoid_collateral:
    return first, candidates_fn(obj_pos[first, :2])[2]

  pending_slots = jnp.zeros(episode.layout.active.shape, bool).at[g.obj].max(state.remaining)

  def per_goal(i):
    s = g.obj[i]
    targets, prio, _ = candidates_fn(obj_pos[s, :2])
    clean = jax.vmap(lambda t: push_is_clean(episode, obj_pos, obj_quat, s, t, pending_slots,
                                             clearance=clearance, margin=margin,
                                             pending_clearance=pending_clearance))(targets)
    if prefer is None:
      return targets, prio, clean, jnp.zeros(clean.shape, jnp.float32)
    pref = jax.vmap(lambda t: prefer(episode, obj_pos, obj_quat, s, t))(targets)
    if pref.dtype == jnp.bool_:
      pref = pref.astype(jnp.float32) - 1.0  # preferred 0, else -1
    return targets, prio, clean, pref

  # targets [G, K, 2], prio [G], clean and pref [G, K] (liked: pref >= 0)
  targets, prio, clean, pref = jax.vmap(per_goal)(jnp.arange(g.obj.shape[0]))
  usable = clean & state.remaining[:, None]
  has_liked = jnp.any(usable & (pref >= 0.0), -1)
  num_g = g.obj.shape[0]
  rank = prio * num_g - jnp.arange(num_g) + jnp.where(has_liked, 4.0 * num_g, 0.0)
  score = jnp.where(jnp.any(usable, -1), rank, -jnp.inf)
  gi = jnp.argmax(score)
  ki = jnp.argmax(jnp.where(usable[gi], pref[gi], -jnp.inf))
  found = jnp.any(usable)
  slot = jnp.where(found, g.obj[gi], first)
  fallback = candidates_fn(obj_pos[first, :2])[2]
  return slot, jnp.where(found, targets[gi, ki], fallback)


def to_action(start_xy, target_xy) -> base.Action:
  return base.clip_action(base.Action(*push_action(start_xy, target_xy)))


def make_oracle(candidates, avoid_collateral: bool = True, clearance: float = 0.0,
                margin: float = 0.0, start=None, prefer=None, pending_clearance: float = 0.0):
  """A sweep task's oracle: candidates(episode) -> candidates_fn of `choose_push`.
  start(episode, obj_pos, obj_quat, slot, target) -> pose0 xy [2]; None: the block centre (VIMA).
  prefer, pending_clearance: see `choose_push`."""
  def oracle(key, episode, state, obj_pos, obj_quat) -> base.Action:
    del key
    s, t = choose_push(episode, state, obj_pos, obj_quat, candidates(episode), avoid_collateral,
                       clearance, margin, prefer, pending_clearance)
    pose0 = obj_pos[s, :2] if start is None else start(episode, obj_pos, obj_quat, s, t)
    return to_action(pose0, t)
  return oracle
