"""ONE compiled rollout for every task, policy and executor: reset, then (act -> execute -> evaluate)
as a `lax.scan` with a done mask, written for ONE env and batched by the single vmap of
`make_rollout` (the executor step is batched, see below).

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
steps; an env whose limit is smaller is masked as done. Step s of an episode uses the key
`step_key(key, s)` = fold_in(key, s), whatever the set's max_steps. gen, the oracle table and eval
run the same per-env steps in `vimajax.rollout_queue`'s while_loop (lockstep that stops when the
last env is done, or the episode queue); this scan is the reference those are tested against.

Executors take a BATCH step (see the section below): the per-env parts (policy, task checks,
reset) are written for ONE env and vmapped in `batched_rollout`; the executor alone sees the batch.
* `KinematicExecutor` (tests, CPU): ideal suction pick-place (`vimajax.tasks.kinematic`) and a
  kinematic spatula push (`vimajax.tasks.sweeps.kinematic_push`) with the task's constraint check
  at `num_sub` blade positions. It says nothing about the real primitives.
* `PhysicsExecutor`: `vimajax.primitives.batch_run_mixed` (each env its end effector's primitive,
  one loop; `batch_run` when the set uses one end effector) in the MJX world, JAX or Warp (env b
  is world b); the constraint check runs on the settled poses only.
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

from vimajax.layout import SPATULA, SUCTION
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


@struct.dataclass
class _Carry:
  """Rollout state of one env between steps."""
  es: object  # executor state
  ts: base.TaskState
  pc: object  # policy carry
  done: jnp.ndarray
  succ: jnp.ndarray
  fail: jnp.ndarray
  steps: jnp.ndarray


def _start(taskset, policy, executor, include, episode, prompt, env_index) -> _Carry:
  """ONE env: reset with the action-less evaluation of §9.3."""
  es = executor.reset(episode, env_index)
  pos, quat = executor.poses(es)
  ts = taskset.init_state(episode)
  ts, _, _ = taskset.evaluate(episode, ts, pos, quat, include)
  f = jnp.asarray(False)
  return _Carry(es, ts, policy.init_carry(episode, prompt), f, f, f, jnp.zeros((), jnp.int32))


def _act(policy, executor, observer, episode, c: _Carry, key):
  """ONE env: observe and act. -> (policy carry, clipped Action)."""
  pos, quat = executor.poses(c.es)
  images = observer(episode, pos, quat, c.es) if policy.needs_images else None
  pc2, a = policy.act(c.pc, Obs(pos, quat, c.ts, episode.layout.ee, c.steps, images), key)
  return pc2, base.clip_action(a)


def _finish_step(taskset, executor, include, episode, c: _Carry, pc2, es2, ts2, limit):
  """ONE env: evaluate after the step; an env done before it keeps its carry."""
  pos2, quat2 = executor.poses(es2)
  ts2, s, fl = taskset.evaluate(episode, ts2, pos2, quat2, include)
  keep = lambda old, new: jax.tree.map(lambda o, n: jnp.where(c.done, o, n), old, new)
  ts2, pc2 = keep(c.ts, ts2), keep(c.pc, pc2)
  succ2, fail2 = jnp.where(c.done, c.succ, s), jnp.where(c.done, c.fail, fl)
  steps2 = c.steps + (~c.done).astype(jnp.int32)
  done2 = c.done | succ2 | fail2 | (steps2 >= limit)
  return c.replace(es=es2, ts=ts2, pc=pc2, done=done2, succ=succ2, fail=fail2, steps=steps2)


def step_key(key, step):
  """The key of an episode's `step`: fold_in(key, step), independent of the TaskSet's max_steps
  (so a task's episodes do not change with the other tasks of its batch or program)."""
  return jax.random.fold_in(key, step)


def batched_rollout(taskset: TaskSet, policy: Policy, executor, episodes: Episode, prompts, keys,
                    *, observer=None, include_oracle_goals: bool = False) -> Records:
  """A BATCH (leading axis B): reset, then `taskset.max_steps` scan steps of act -> clip ->
  execute -> evaluate; done = success | failure | step limit. Everything per env is written for
  ONE env and vmapped here; only the executor takes the batch (see the executors above). Env b
  gets world id b. prompts: PromptObs [B] or None; keys [B]."""
  if policy.needs_images and observer is None:
    raise TaskError(f"policy {policy.name!r} needs images: pass an observer")
  inc = include_oracle_goals
  n = episodes.task_id.shape[0]
  limit = jax.vmap(taskset.limit)(episodes.task_id)
  c0 = jax.vmap(functools.partial(_start, taskset, policy, executor, inc))(
      episodes, prompts, jnp.arange(n, dtype=jnp.int32))
  pos0, quat0 = jax.vmap(executor.poses)(c0.es)
  check = taskset.constraint_check
  steps = jnp.arange(taskset.max_steps)
  step_keys = jax.vmap(lambda s: jax.vmap(lambda k: step_key(k, s))(keys))(steps)  # [T, B]

  def body(c, k):
    pc2, a = jax.vmap(functools.partial(_act, policy, executor, observer))(episodes, c, k)
    es2, ts2 = executor.execute(c.es, episodes, a, ~c.done, c.ts, check)
    c2 = jax.vmap(functools.partial(_finish_step, taskset, executor, inc))(
        episodes, c, pc2, es2, ts2, limit)
    p2, q2 = jax.vmap(executor.poses)(c2.es)
    return c2, (a, ~c.done, c2.succ, c2.fail, p2, q2)

  c, (a, acted, s, fl, p, q) = jax.lax.scan(body, c0, step_keys)
  t1 = lambda x: jnp.swapaxes(x, 0, 1)  # [T, B, ...] -> [B, T, ...]
  return Records(action=jax.tree.map(t1, a), acted=t1(acted), success=t1(s), failure=t1(fl),
                 obj_pos=jnp.concatenate([pos0[:, None], t1(p)], 1),
                 obj_quat=jnp.concatenate([quat0[:, None], t1(q)], 1),
                 final_success=c.succ, final_failure=c.fail, steps=c.steps,
                 truncated=~c.succ & ~c.fail & (c.steps >= limit), limit=limit)


GROUPED_MIN_BATCH = 256  # batches from this size sample task by task (`make_sampler`)


def make_sampler(taskset: TaskSet, grouped: bool | None = None):
  """keys [B] (typed or raw uint32 [B, 2]), task_ids int [B] (host values) -> Episode [B].

  Mixed: jit(vmap(taskset.sample)). Under vmap the task switch becomes a select, so every env runs
  EVERY task's sampler, rejection loops included. Grouped: each task's envs go through that task's
  own jit(vmap(sample)) (batch padded to a power of two, so few programs), then back into request
  order: the same episodes, bit for bit (tests/test_rollout.py); on the CPU 5.3x faster for 52
  envs of the 13 train tasks (0.21 -> 0.04 s), for more compiles (13 small programs vs one).
  grouped None: grouped from GROUPED_MIN_BATCH envs (the GPU's batches), mixed below (tests)."""
  mixed = jax.jit(jax.vmap(taskset.sample))
  if grouped is False or len(taskset.tasks) == 1:
    return mixed
  own = [jax.jit(jax.vmap(functools.partial(lambda k, t, c: t.sample(k, c), t=t, c=c)))
         for t, c in zip(taskset.tasks, taskset.cfgs)]

  def sample(keys, task_ids):
    n = len(task_ids)
    if not (grouped or n >= GROUPED_MIN_BATCH):
      return mixed(keys, task_ids)
    branch = taskset.branch_of[np.asarray(task_ids)]
    parts, order = [], []
    for b in np.unique(branch):
      idx = np.flatnonzero(branch == b)
      size = 1 << int(len(idx) - 1).bit_length()
      pad = np.concatenate([idx, np.repeat(idx[-1:], size - len(idx))])
      parts.append(jax.tree.map(lambda x, m=len(idx): x[:m], own[int(b)](keys[pad])))
      order.append(idx)
    inverse = np.empty(n, np.int64)
    inverse[np.concatenate(order)] = np.arange(n)
    return jax.tree.map(lambda *xs: jnp.concatenate(xs)[inverse], *parts)

  return sample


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


def make_rollout(taskset: TaskSet, policy: Policy, executor, *, observer=None,
                 include_oracle_goals: bool = False):
  """The batched rollout, compiled once per batch shape: (episodes [B], prompts [B] or None,
  keys [B]) -> Records [B]."""
  executor = prepared_executor(taskset, executor)
  return jax.jit(functools.partial(batched_rollout, taskset, policy, executor, observer=observer,
                                   include_oracle_goals=include_oracle_goals))
