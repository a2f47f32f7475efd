"""TEST / DEBUG TOOL: an ideal executor that applies actions kinematically, with no physics.

`apply_action` stands in for the suction pick-and-place primitive (§1.6): the topmost movable
object whose footprint contains the pick point is carried rigidly by the tool, so its new yaw is
yaw + yaw(pose1) - yaw(pose0) and its frame follows the tool; it is set down resting on the table or
on a movable object under its new centre. `apply_push` stands in for the spatula push with
`vimajax.tasks.sweep_push.kinematic_push` and runs the task's in-motion `constraint_check` at
`num_sub` blade positions. `rollout` runs reset's action-less evaluation and then oracle steps
until done or `max_steps`, with the executor of the task's end effector. It checks oracle and
success logic over many seeds; it says nothing about whether the real primitives can do the same.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from vimajax.layout import SPATULA
from vimajax.tasks import base
from vimajax.tasks.sweep_push import checked_push


def _yaw_xyzw(q) -> jnp.ndarray:
  return base.yaw_of_quat(jnp.stack([q[3], q[0], q[1], q[2]]))


def apply_action(episode: base.Episode, obj_pos, obj_quat, action: base.Action):
  """One ideal pick-and-place: obj_pos [S, 3], obj_quat [S, 4] (w, x, y, z) -> the same after."""
  lay = episode.layout
  yaw = base.yaw_of_quat(obj_quat)
  pick, place = action.pose0_position, action.pose1_position
  under = jax.vmap(base.footprint_contains, (0, 0, 0, 0, None))(
      lay.obj_type, lay.size, obj_pos, yaw, pick)  # [S]
  can = under & lay.active & ~lay.fixed & jnp.asarray(base.MOVABLE)[lay.obj_type]
  top = jnp.where(can, obj_pos[:, 2] + lay.size[:, 2] / 2, -jnp.inf)
  s = jnp.argmax(top)
  grasped = jnp.any(can)
  dyaw = _yaw_xyzw(action.pose1_rotation) - _yaw_xyzw(action.pose0_rotation)
  new_xy = place + base.rot2(dyaw, obj_pos[s, :2] - pick)
  new_yaw = yaw[s] + dyaw
  # Rest on the highest other movable object under the new centre, else on the table.
  others = jnp.arange(lay.active.shape[0]) != s
  below = jax.vmap(base.footprint_contains, (0, 0, 0, 0, None))(
      lay.obj_type, lay.size, obj_pos, yaw, new_xy) & others & lay.active & ~lay.fixed
  floor = jnp.max(jnp.where(below, obj_pos[:, 2] + lay.size[:, 2] / 2, 0.0))
  new_pos = jnp.concatenate([new_xy, (floor + lay.size[s, 2] / 2)[None]])
  pos = jnp.where(grasped, obj_pos.at[s].set(new_pos), obj_pos)
  quat = jnp.where(grasped, obj_quat.at[s].set(base.quat_of_yaw(new_yaw)), obj_quat)
  return pos, quat


def apply_push(episode: base.Episode, state, obj_pos, obj_quat, action: base.Action, check,
               num_sub: int = 16):
  """One kinematic push of the movable slots; check(state, pos, quat) -> state runs at `num_sub`
  blade positions. Returns (obj_pos [S, 3], obj_quat [S, 4], state); yaws are kept."""
  movable = episode.layout.active & ~episode.layout.fixed
  pos, state = checked_push(obj_pos, obj_quat, movable, action.pose0_position,
                            action.pose1_position, state, check, num_sub)
  return pos, obj_quat, state


def execute(episode: base.Episode, state, obj_pos, obj_quat, action: base.Action, check,
            num_sub: int = 16, ee: int | None = None):
  """The ideal executor of the end effector: `apply_push` with the spatula, else `apply_action`.
  `ee` (a Python int) fixes it statically; None reads the (traced) `layout.ee`, so both run and
  one is selected. Returns (obj_pos [S, 3], obj_quat [S, 4], state)."""
  pick = lambda: (*apply_action(episode, obj_pos, obj_quat, action), state)
  push = lambda: apply_push(episode, state, obj_pos, obj_quat, action, check, num_sub)
  if ee is not None:
    return push() if ee == SPATULA else pick()
  on = episode.layout.ee == SPATULA
  return jax.tree.map(lambda x, y: jnp.where(on, x, y), push(), pick())


def rollout(task, key, episode: base.Episode, max_steps: int, include_oracle_goals=True,
            num_sub: int = 16):
  """Oracle + ideal executor on ONE env. Returns dict(success, failure, steps, obj_pos, obj_quat,
  state).

  `task` is a registry entry (vimajax.tasks.TASKS[name]); `max_steps` a Python int. Spatula tasks
  push with `apply_push` (their module's `constraint_check` at `num_sub` blade positions), the
  others pick and place with `apply_action`.
  """
  constraint = getattr(task.module, "constraint_check", lambda e, s, p, q: s)
  check = lambda s, p, q: constraint(episode, s, p, q)
  pos, quat = base.initial_object_pose(episode.layout)
  state = task.init_state(episode)
  state, _, _ = task.evaluate(episode, state, pos, quat, include_oracle_goals)  # reset's step

  def body(carry, k):
    pos, quat, state, done, succ, fail, steps = carry
    a = task.oracle(k, episode, state, pos, quat)
    npos, nquat, nstate = execute(episode, state, pos, quat, a, check, num_sub, task.ee)
    nstate, s, f = task.evaluate(episode, nstate, npos, nquat, include_oracle_goals)
    keep = lambda old, new: jax.tree.map(lambda o, n: jnp.where(done, o, n), old, new)
    steps = steps + (~done).astype(jnp.int32)
    return (keep(pos, npos), keep(quat, nquat), keep(state, nstate), done | s | f,
            jnp.where(done, succ, s), jnp.where(done, fail, f), steps), None

  init = (pos, quat, state, jnp.asarray(False), jnp.asarray(False), jnp.asarray(False),
          jnp.zeros((), jnp.int32))
  (pos, quat, state, _, succ, fail, steps), _ = jax.lax.scan(
      body, init, jax.random.split(key, max_steps))
  return dict(success=succ, failure=fail, steps=steps, obj_pos=pos, obj_quat=quat, state=state)


def sample_and_rollout(task, cfg, key, max_steps: int | None = None):
  """Sample one episode of `task` with `cfg` and roll the oracle out on it (ONE env; vmap over
  keys [B] for a batch). -> (Episode, `rollout` dict); max_steps defaults to cfg.oracle_max_steps."""
  k1, k2 = jax.random.split(key)
  episode = task.sample(k1, cfg)
  steps = cfg.oracle_max_steps if max_steps is None else max_steps
  return episode, rollout(task, k2, episode, steps)
