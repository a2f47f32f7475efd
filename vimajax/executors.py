"""The executors of `vimajax.rollout` (which re-exports this module's names): `KinematicExecutor`
(ideal, no physics), `PhysicsExecutor` (the MJX primitives) and `prepared_executor`, which sets a
PhysicsExecutor up for a TaskSet."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from vimajax.layout import SPATULA, SUCTION
from vimajax.taskset import TaskSet
from vimajax.tasks import base, kinematic
from vimajax.tasks.base import Action, Episode


# ------------------------------------------------------------------------------ executors
# An executor applies one Action per env to a BATCH: `execute(es [B], episodes [B], actions [B],
# live bool [B], states [B], check) -> (es [B], states [B])`, where envs with ~live stand still and
# `check(episode, state, pos, quat)` (one env) is the task's in-motion constraint check. `reset(episode,
# world_id)` and `poses(es)` are on ONE env (vmapped by the rollout). The batch form lets the
# physics executor run each primitive as one while_loop over the whole batch (early exit), which
# MJX-Warp needs: its contact buffer is shared by all worlds and cannot pass through a vmapped
# while_loop or lax.cond.
def _where(take, a, b):
  """Per env (leading axis B) select of pytrees: a where take, else b."""
  def one(x, y):
    t = take.reshape(take.shape + (1,) * (x.ndim - take.ndim))
    return jnp.where(t, x, y)
  return jax.tree.map(one, a, b)


@dataclasses.dataclass(frozen=True)
class KinematicExecutor:
  """Ideal executor (no physics); exec state = (obj_pos [S, 3], obj_quat [S, 4])."""

  num_sub: int = 16  # blade positions at which a push runs the constraint check

  def reset(self, episode: Episode, world_id=0):
    del world_id  # no shared buffers
    return base.initial_object_pose(episode.layout)

  def poses(self, es):
    return es

  def execute_one(self, es, episode: Episode, action: Action, state, check):
    from vimajax.tasks import sweeps
    pos, quat = es
    lay = episode.layout
    sp, sq = kinematic.apply_action(episode, pos, quat, action)
    movable = lay.active & ~lay.fixed
    traj = sweeps.kinematic_push(pos, movable, action.pose0_position, action.pose1_position,
                                 self.num_sub)
    pst = jax.lax.fori_loop(0, self.num_sub, lambda j, s: check(episode, s, traj[j], quat), state)
    push = lay.ee == SPATULA
    sel = lambda a, b: jax.tree.map(lambda x, y: jnp.where(push, x, y), a, b)
    return (sel(traj[-1], sp), sel(quat, sq)), sel(pst, state)

  def execute(self, es, episodes, actions, live, states, check):
    es2, st2 = jax.vmap(lambda e, ep, a, s: self.execute_one(e, ep, a, s, check))(
        es, episodes, actions, states)
    return _where(live, es2, es), _where(live, st2, states)


@dataclasses.dataclass(frozen=True, eq=False)
class PhysicsExecutor:
  """MJX primitives (`vimajax.primitives`); exec state = `vimajax.world.WorldState`.

  With both end effectors in use (`ees`), each step runs ONE loop over the batch
  (`primitives.batch_run_mixed`): every env runs the primitive of its end effector (suction:
  pick-place, spatula: push), and the loop lasts as long as the slowest env. With one end effector,
  `primitives.batch_run` of its primitive. Envs that are not live get a NaN action, which a
  primitive rejects before its first physics step, so they stand still. The task's constraint
  check runs on the settled poses only (the primitives do not expose an in-motion hook)."""

  world: object  # vimajax.world.World
  primitive_config: object = None  # vimajax.primitives.PrimitiveConfig (default when None)
  ees: tuple = (SUCTION, SPATULA)  # end effectors in use (make_rollout sets the TaskSet's)

  def reset(self, episode: Episode, world_id=0):
    """world_id: the env's index in the batch (MJX-Warp keeps one contact buffer for all worlds
    and `World.contacts` keeps the rows of this id)."""
    return self.world.reset(episode.layout, world_id=world_id)

  def poses(self, es):
    return self.world.object_poses(es)

  def execute(self, es, episodes, actions, live, states, check):
    return self.execute_info(es, episodes, actions, live, states, check)[:2]

  def execute_info(self, es, episodes, actions, live, states, check):
    """`execute` that also returns failed bool [B]: the primitive of a live env failed
    (unreachable waypoint, NaN action or physics, step bound; `vimajax.env` reports it)."""
    from vimajax import primitives as prim
    cfg = self.primitive_config or prim.PrimitiveConfig()
    ee = episodes.layout.ee
    masked = lambda on: {k: jnp.where(on.reshape(-1, 1), getattr(actions, k), jnp.nan) for k in
                         ("pose0_position", "pose0_rotation", "pose1_position", "pose1_rotation")}
    if SUCTION in self.ees and SPATULA in self.ees:  # one loop for both kinds
      on = live & ((ee == SUCTION) | (ee == SPATULA))
      kinds = jnp.where(ee == SPATULA, prim.PUSH, prim.PICK).astype(jnp.int32)
      es, info = prim.batch_run_mixed(self.world, es, masked(on), kinds, cfg)
      failed = on & info.failed
    else:
      failed = jnp.zeros(live.shape, bool)
      for kind, which in (("pick_place", SUCTION), ("push", SPATULA)):
        if which not in self.ees:
          continue
        on = live & (ee == which)
        es, info = prim.batch_run(self.world, es, masked(on), kind, cfg)
        failed = failed | (on & info.failed)
    pos, quat = jax.vmap(self.world.object_poses)(es)
    st2 = jax.vmap(check)(episodes, states, pos, quat)
    return es, _where(live, st2, states), failed


def prepared_executor(taskset: TaskSet, executor):
  """A PhysicsExecutor set up for the task set: its end effectors (`ees`) and the primitive config
  with the model-derived gains (host work, done once rather than in every trace)."""
  if isinstance(executor, PhysicsExecutor):
    from vimajax import primitives as prim
    ees = tuple(sorted({int(t.ee) for t in taskset.tasks}))
    w = executor.world
    cfg = prim.with_model(executor.primitive_config or prim.PrimitiveConfig(), w.m, w.ix.arm_dof)
    executor = dataclasses.replace(executor, ees=ees, primitive_config=cfg)
  return executor
