"""Shared success rules and the generic oracle of the tasks (spec §6.1-6.5), for ONE env.

`obj_pos` [S, 3] and `obj_quat` [S, 4] (w, x, y, z) are the physics poses of the object slots.
"""
from __future__ import annotations

import jax.numpy as jnp

from vimajax.tasks.episode import (WORKSPACE_HIGH, WORKSPACE_LOW, Action, Episode, Goals,
                                   TaskError, TaskState, clip_action)
from vimajax.tasks.geometry import footprint_point, ref_xy, rot2, yaw_close, yaw_of_quat


def object_ref(episode: Episode, obj_pos, obj_quat) -> tuple[jnp.ndarray, jnp.ndarray]:
  """Reference xy [S, 2] and yaw [S] of every slot."""
  yaw = yaw_of_quat(obj_quat)
  return ref_xy(episode.layout.obj_type, obj_pos, yaw), yaw


def goal_matches(episode: Episode, ref, yaw) -> jnp.ndarray:
  """Pose match of each goal's object with its target (§6.1), bool [G]; strict `<` pos_eps."""
  g = episode.goals
  d = jnp.linalg.norm(ref[g.obj] - g.pos[:, :2], axis=-1)
  return (d < episode.pos_eps) & yaw_close(yaw[g.obj], g.yaw, g.symmetry)


def testable(state: TaskState, goals: Goals, include_oracle_goals) -> jnp.ndarray:
  """Goals the update may test: pending, and not oracle-only unless in data-generation mode."""
  return state.remaining & (jnp.asarray(include_oracle_goals) | ~goals.oracle_only)


def update_policy_f(state: TaskState, goals: Goals, matched, tested) -> TaskState:
  """Policy F (§6.2): only the first tested goal may be removed this step."""
  first = jnp.argmax(tested)
  hit = jnp.any(tested) & matched[first]
  remove = hit & (jnp.arange(tested.shape[0]) == first)
  return _remove(state, remove)


def update_policy_a(state: TaskState, goals: Goals, matched, tested) -> TaskState:
  """Policy A (§6.2): every tested goal that matches is removed this step."""
  return _remove(state, tested & matched)


def _remove(state: TaskState, remove) -> TaskState:
  return state.replace(remaining=state.remaining & ~remove,
                       n_removed=state.n_removed + jnp.sum(remove).astype(jnp.int32))


def distractor_violation(episode: Episode, ref, yaw) -> jnp.ndarray:
  """§6.3 over every non-oracle goal ever created, bool []."""
  g, eps = episode.goals, episode.pos_eps
  goal_ok = g.valid & ~g.oracle_only  # [G]
  dis = episode.distractor & episode.layout.active  # [S]
  # Rule 1: a distractor at a goal's target (position only).
  d1 = jnp.linalg.norm(ref[None, :, :] - g.pos[:, None, :2], axis=-1)  # [G, S]
  rule1 = d1 < eps
  # Rule 2: a goal's object on a distractor's pose, with the object's own symmetry.
  d2 = jnp.linalg.norm(ref[g.obj][:, None, :] - ref[None, :, :], axis=-1)  # [G, S]
  rule2 = (d2 < eps) & yaw_close(yaw[g.obj][:, None], yaw[None, :], g.symmetry[:, None])
  return jnp.any((rule1 | rule2) & goal_ok[:, None] & dis[None, :])


def outside_workspace(xy) -> jnp.ndarray:
  """xy [..., 2] outside the inclusive box [0.25, 0.75] x [-0.5, 0.5]."""
  lo, hi = jnp.asarray(WORKSPACE_LOW), jnp.asarray(WORKSPACE_HIGH)
  return jnp.any((xy < lo) | (xy > hi), axis=-1)


def pending_out_of_workspace(episode: Episode, pending, ref, first_only: bool) -> jnp.ndarray:
  """§6.4: an object of the pending goals (or only the first one) outside the workspace, bool []."""
  out = outside_workspace(ref[episode.goals.obj]) & pending  # [G]
  if first_only:
    return jnp.any(pending) & out[jnp.argmax(pending)]
  return jnp.any(out)


def evaluate_generic(episode: Episode, state: TaskState, obj_pos, obj_quat, include_oracle_goals,
                     *, policy: str, first_only_workspace: bool, distractor_when_done: bool,
                     tested=None):
  """The common success/failure rule of the suction tasks (§6.2-6.4, §7.0).

  policy "F" or "A"; `first_only_workspace` for tasks 01/06/07/08; `distractor_when_done` for
  tasks 04/05 (the distractor check runs only once the required goals are done, else every step).
  `tested` optionally narrows the goals the update may test (task 05 hides its restore phase).
  Returns (state, success [], failure []).
  """
  if policy not in ("F", "A"):
    raise TaskError(f"unknown goal policy {policy!r}; valid: F, A")
  g = episode.goals
  ref, yaw = object_ref(episode, obj_pos, obj_quat)
  matched = goal_matches(episode, ref, yaw)
  t = testable(state, g, include_oracle_goals)
  if tested is not None:
    t = t & tested
  update = update_policy_f if policy == "F" else update_policy_a
  state = update(state, g, matched, t)
  state = state.replace(num_steps=state.num_steps + 1)
  required = state.remaining & ~g.oracle_only
  done = ~jnp.any(required)
  violation = distractor_violation(episode, ref, yaw)
  if distractor_when_done:
    failure = done & violation
  else:
    failure = violation
  success = done & ~failure
  out = pending_out_of_workspace(episode, required, ref, first_only_workspace)
  failure = failure | (~success & out)
  return state, success, failure


def place_action(pick_xy, obj_ref_xy, obj_yaw, target_xy, target_yaw) -> Action:
  """§6.5 steps 5-7: pick with identity rotation; place rotation R_target·R_z(-ψ) so the
  object's reference point lands on the target with the target yaw. Clipped."""
  a = target_yaw - obj_yaw
  place = target_xy + rot2(a, pick_xy - obj_ref_xy)
  h = 0.5 * a
  ident = jnp.array([0.0, 0.0, 0.0, 1.0], jnp.float32)
  q1 = jnp.stack([0.0 * h, 0.0 * h, jnp.sin(h), jnp.cos(h)]).astype(jnp.float32)
  return clip_action(Action(pick_xy.astype(jnp.float32), ident, place.astype(jnp.float32), q1))


def oracle_generic(key, episode: Episode, state: TaskState, obj_pos, obj_quat) -> Action:
  """Generic oracle (§6.5) on the first pending goal, oracle-only goals included.

  With one object per goal, steps 2-3 reduce to that object. Occlusion in the top-down mask is not
  modelled (the object is always taken as visible). If no goal is pending the action is computed
  for the last goal; callers stop stepping once the episode is done.
  """
  g = episode.goals
  i = jnp.argmax(state.remaining)
  i = jnp.where(jnp.any(state.remaining), i, jnp.argmax(jnp.cumsum(g.valid)))
  slot = g.obj[i]
  lay = episode.layout
  ref, yaw = object_ref(episode, obj_pos, obj_quat)
  pick = footprint_point(key, lay.obj_type[slot], lay.size[slot], obj_pos[slot], yaw[slot])
  return place_action(pick, ref[slot], yaw[slot], g.pos[i, :2], g.yaw[i])
