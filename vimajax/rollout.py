"""ONE compiled rollout for every task, policy and executor: reset, then (act -> execute -> evaluate)
as a `lax.scan` with a done mask, written for ONE env and batched by the single vmap of
`make_rollout`.

Mixed-task batches. Every task returns the same pytrees (`vimajax.tasks.base`: `Episode` with
MAX_GOALS goal slots, MAX_OBJECTS object slots, NUM_PARAMS task parameters and a PromptSpec of
MAX_PLACEHOLDERS images; `TaskState` with NUM_FLAGS latched flags), so one struct already fits all
17 tasks and no extra padding is needed. A `TaskSet` holds the tasks of one batch (with their
level configs closed over as static Python values) and dispatches each task function with
`lax.switch` on the branch of `episode.task_id`; under vmap XLA evaluates the cheap task branches
of every env and selects, so one program serves any mix of the set's tasks. Task ids outside the
set fall to branch 0 (`TaskSet.check_ids` rejects them on the host first).

Step limits (vima-bench §6.8): evaluation stops an env after `oracle_max_steps + bonus_steps`
actions (bonus 2, VIMA's demo; the value read at construction, so follow_motion gets 4 + 2); data
generation passes bonus_steps=0 and construction_limit=False. The scan runs `TaskSet.max_steps`
steps; an env whose limit is smaller is masked as done.

Executors apply an `Action` to one env and expose object poses:
* `KinematicExecutor` (tests, CPU): ideal suction pick-place (`vimajax.tasks.kinematic`) and a
  kinematic spatula push (`vimajax.tasks.sweeps.kinematic_push`) with the task's constraint check
  at `num_sub` blade positions. It says nothing about the real primitives.
* `PhysicsExecutor`: `vimajax.primitives.pick_place` / `push` in the MJX world; the task's
  constraint check runs on the settled poses only (the primitives do not expose the in-motion
  hook yet).
Observers (what a learned policy sees: `observer(episode, pos, quat, exec_state) -> models.Images`)
live in `vimajax.policy` (CpuObserver for CPU tests, WarpObserver for the GPU).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vimajax.layout import SPATULA
from vimajax.policy import Obs, Policy, PromptObs
from vimajax.tasks import TaskError, get_task, task_config
from vimajax.tasks import base, kinematic
from vimajax.tasks.base import Action, Episode, TASK_NAMES


class TaskSet:
  """The tasks of one batch with their configs; `lax.switch` dispatch on `episode.task_id`.

  names: task names (any of ALL_TASKS); level: a partition name ("train", "L1".."L4") whose
  pools are applied, or None for code defaults; configs: optional {name: Config} overriding the
  level's (e.g. a robustness variant). bonus_steps / construction_limit: see module docstring.
  """

  def __init__(self, names, level: str | None = "L1", *, configs: dict | None = None,
               bonus_steps: int = 2, construction_limit: bool = True):
    names = tuple(names)
    if not names:
      raise TaskError("a TaskSet needs at least one task")
    if len(set(names)) != len(names):
      raise TaskError(f"duplicate task names in {names}")
    self.names, self.level, self.bonus_steps = names, level, int(bonus_steps)
    self.tasks = tuple(get_task(n) for n in names)
    configs = dict(configs or {})
    bad = sorted(set(configs) - set(names))
    if bad:
      raise TaskError(f"configs given for tasks {bad} not in the set {list(names)}")
    self.cfgs = tuple(configs.get(n) or (task_config(n, level) if level else t.default_config())
                      for n, t in zip(names, self.tasks))
    self.task_ids = np.asarray([t.task_id for t in self.tasks], np.int32)
    self.branch_of = np.zeros(len(TASK_NAMES), np.int32)
    self.member = np.zeros(len(TASK_NAMES), bool)
    self.branch_of[self.task_ids] = np.arange(len(names))
    self.member[self.task_ids] = True

    def limit(cfg):
      n = getattr(cfg, "oracle_max_steps_at_construction", None) if construction_limit else None
      return int(cfg.oracle_max_steps if n is None else n) + self.bonus_steps

    self.limits = np.asarray([limit(c) for c in self.cfgs], np.int32)
    self.max_steps = int(self.limits.max())

  def __repr__(self):
    return f"TaskSet({list(self.names)}, level={self.level!r}, bonus_steps={self.bonus_steps})"

  # -------------------------------------------------------------------------- host helpers
  def check_ids(self, task_ids) -> np.ndarray:
    ids = np.asarray(task_ids, np.int32)
    if ids.size and (ids.min() < 0 or ids.max() >= len(TASK_NAMES) or not self.member[ids].all()):
      raise TaskError(f"task ids {sorted(set(ids.tolist()))} not all in the set "
                      f"{dict(zip(self.names, self.task_ids.tolist()))}")
    return ids

  def task_id(self, name: str) -> int:
    if name not in self.names:
      raise TaskError(f"task {name!r} not in the set; its tasks: {', '.join(self.names)}")
    return int(self.task_ids[self.names.index(name)])

  def prompt(self, episode) -> str:
    """Host: the prompt string of ONE numpy episode."""
    tid = int(np.asarray(episode.task_id))
    return self.tasks[int(self.branch_of[tid])].prompt(episode)

  # -------------------------------------------------------------------------- traced dispatch
  def _switch(self, task_id, fns, *args):
    if len(fns) == 1:
      return fns[0](*args)
    return jax.lax.switch(jnp.asarray(self.branch_of)[task_id], fns, *args)

  def sample(self, key, task_id) -> Episode:
    fns = [functools.partial(lambda k, t, c: t.sample(k, c), t=t, c=c)
           for t, c in zip(self.tasks, self.cfgs)]
    return self._switch(task_id, fns, key)

  def init_state(self, episode):
    return self._switch(episode.task_id, [t.init_state for t in self.tasks], episode)

  def evaluate(self, episode, state, obj_pos, obj_quat, include_oracle_goals: bool):
    fns = [functools.partial(lambda e, s, p, q, t: t.evaluate(e, s, p, q, include_oracle_goals),
                             t=t) for t in self.tasks]
    return self._switch(episode.task_id, fns, episode, state, obj_pos, obj_quat)

  def oracle(self, key, episode, state, obj_pos, obj_quat) -> Action:
    fns = [t.oracle for t in self.tasks]
    return self._switch(episode.task_id, fns, key, episode, state, obj_pos, obj_quat)

  def constraint_check(self, episode, state, obj_pos, obj_quat):
    """The in-motion check of the sweep tasks (identity for the others)."""
    ident = lambda e, s, p, q: s
    fns = [getattr(t.module, "constraint_check", ident) for t in self.tasks]
    if all(f is ident for f in fns):
      return state
    return self._switch(episode.task_id, fns, episode, state, obj_pos, obj_quat)

  def limit(self, task_id):
    return jnp.asarray(self.limits)[jnp.asarray(self.branch_of)[task_id]]


# ------------------------------------------------------------------------------ executors
@dataclasses.dataclass(frozen=True)
class KinematicExecutor:
  """Ideal executor (no physics); exec state = (obj_pos [S, 3], obj_quat [S, 4])."""

  num_sub: int = 16  # blade positions at which a push runs the constraint check

  def reset(self, episode: Episode):
    return base.initial_object_pose(episode.layout)

  def poses(self, es):
    return es

  def execute(self, es, episode: Episode, action: Action, state, check):
    from vimajax.tasks import sweeps
    pos, quat = es
    lay = episode.layout
    sp, sq = kinematic.apply_action(episode, pos, quat, action)
    movable = lay.active & ~lay.fixed
    traj = sweeps.kinematic_push(pos, movable, action.pose0_position, action.pose1_position,
                                 self.num_sub)
    pst = jax.lax.fori_loop(0, self.num_sub, lambda j, s: check(s, traj[j], quat), state)
    push = lay.ee == SPATULA
    sel = lambda a, b: jax.tree.map(lambda x, y: jnp.where(push, x, y), a, b)
    return (sel(traj[-1], sp), sel(quat, sq)), sel(pst, state)


@dataclasses.dataclass(frozen=True, eq=False)
class PhysicsExecutor:
  """MJX primitives; exec state = `vimajax.world.WorldState`."""

  world: object  # vimajax.world.World
  primitive_config: object = None  # vimajax.primitives.PrimitiveConfig (default when None)

  def reset(self, episode: Episode):
    return self.world.reset(episode.layout)

  def poses(self, es):
    return self.world.object_poses(es)

  def execute(self, es, episode: Episode, action: Action, state, check):
    from vimajax import primitives as prim
    cfg = self.primitive_config or prim.PrimitiveConfig()
    a = dict(pose0_position=action.pose0_position, pose0_rotation=action.pose0_rotation,
             pose1_position=action.pose1_position, pose1_rotation=action.pose1_rotation)
    st = jax.lax.cond(episode.layout.ee == SPATULA,
                      lambda s: prim.push(self.world, s, a, cfg)[0],
                      lambda s: prim.pick_place(self.world, s, a, cfg)[0], es)
    pos, quat = self.world.object_poses(st)
    return st, check(state, pos, quat)


# ------------------------------------------------------------------------------ the rollout
@struct.dataclass
class Records:
  """Per-env outcome of one rollout (a batch adds a leading axis). T = TaskSet.max_steps."""

  action: Action  # [T, ...] the (clipped) action of every step (garbage where ~acted)
  acted: jnp.ndarray  # bool [T] step t was executed (the env was not done before it)
  success: jnp.ndarray  # bool [T] success after step t
  failure: jnp.ndarray  # bool [T]
  obj_pos: jnp.ndarray  # float32 [T + 1, S, 3] poses at reset and after every step (frozen when done)
  obj_quat: jnp.ndarray  # float32 [T + 1, S, 4]
  final_success: jnp.ndarray  # bool []
  final_failure: jnp.ndarray  # bool []
  steps: jnp.ndarray  # int32 [] actions executed
  truncated: jnp.ndarray  # bool [] stopped by the step limit without success or failure
  limit: jnp.ndarray  # int32 [] the env's step limit


def rollout(taskset: TaskSet, policy: Policy, executor, episode: Episode, prompt: PromptObs | None,
            key, *, observer=None, include_oracle_goals: bool = False) -> Records:
  """ONE env: reset (with the action-less evaluation of §9.3), then `taskset.max_steps` scan
  steps of act -> clip -> execute -> evaluate; done = success | failure | step limit."""
  if policy.needs_images and observer is None:
    raise TaskError(f"policy {policy.name!r} needs images: pass an observer")
  limit = taskset.limit(episode.task_id)
  es = executor.reset(episode)
  pos, quat = executor.poses(es)
  ts = taskset.init_state(episode)
  ts, _, _ = taskset.evaluate(episode, ts, pos, quat, include_oracle_goals)
  pc = policy.init_carry(episode, prompt)
  check = lambda s, p, q: taskset.constraint_check(episode, s, p, q)
  f = jnp.asarray(False)

  def body(carry, k):
    es, ts, pc, done, succ, fail, steps = carry
    pos, quat = executor.poses(es)
    images = observer(episode, pos, quat, es) if policy.needs_images else None
    obs = Obs(pos, quat, ts, episode.layout.ee, steps, images)
    pc2, a = policy.act(pc, obs, k)
    a = base.clip_action(a)
    es2, ts2 = executor.execute(es, episode, a, ts, check)
    pos2, quat2 = executor.poses(es2)
    ts2, s, fl = taskset.evaluate(episode, ts2, pos2, quat2, include_oracle_goals)
    keep = lambda old, new: jax.tree.map(lambda o, n: jnp.where(done, o, n), old, new)
    es2, ts2, pc2 = keep(es, es2), keep(ts, ts2), keep(pc, pc2)
    succ2, fail2 = jnp.where(done, succ, s), jnp.where(done, fail, fl)
    steps2 = steps + (~done).astype(jnp.int32)
    done2 = done | succ2 | fail2 | (steps2 >= limit)
    p2, q2 = executor.poses(es2)
    rec = (a, ~done, succ2, fail2, p2, q2)
    return (es2, ts2, pc2, done2, succ2, fail2, steps2), rec

  init = (es, ts, pc, f, f, f, jnp.zeros((), jnp.int32))
  keys = jax.random.split(key, taskset.max_steps)
  (es, ts, pc, done, succ, fail, steps), (a, acted, s, fl, p, q) = jax.lax.scan(body, init, keys)
  return Records(action=a, acted=acted, success=s, failure=fl,
                 obj_pos=jnp.concatenate([pos[None], p]), obj_quat=jnp.concatenate([quat[None], q]),
                 final_success=succ, final_failure=fail, steps=steps,
                 truncated=~succ & ~fail & (steps >= limit), limit=limit)


def make_sampler(taskset: TaskSet):
  """jit(vmap(sample)): keys [B] (typed or raw uint32 [B, 2]), task_ids int [B] -> Episode [B]."""
  return jax.jit(jax.vmap(taskset.sample))


def make_rollout(taskset: TaskSet, policy: Policy, executor, *, observer=None,
                 include_oracle_goals: bool = False):
  """The batched rollout, compiled once per batch shape: (episodes [B], prompts [B] or None,
  keys [B]) -> Records [B]. The only vmap over envs."""
  one = functools.partial(rollout, taskset, policy, executor, observer=observer,
                          include_oracle_goals=include_oracle_goals)
  return jax.jit(jax.vmap(one))
