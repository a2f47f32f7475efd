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

Executors take a BATCH step (see `vimajax.executors`): the per-env parts (policy, task checks,
reset) are written for ONE env and vmapped in `batched_rollout`; the executor alone sees the batch.
* `KinematicExecutor` (tests, CPU): ideal suction pick-place (`vimajax.tasks.kinematic`) and a
  kinematic spatula push (`vimajax.tasks.sweeps.kinematic_push`) with the task's constraint check
  at `num_sub` blade positions. It says nothing about the real primitives.
* `PhysicsExecutor`: `vimajax.primitives.batch_run_mixed` (each env its end effector's primitive,
  one loop; `batch_run` when the set uses one end effector) in the MJX world, JAX or Warp (env b
  is world b); the constraint check runs on the settled poses only.
Observers (what a learned policy sees: `observer(episode, pos, quat, exec_state) -> models.Images`)
live in `vimajax.observers` (CpuObserver for CPU tests, WarpObserver for the GPU).

`TaskSet` and `make_sampler` live in `vimajax.taskset`, the executors in `vimajax.executors`; this
module re-exports them.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from vimajax.executors import (  # noqa: F401
    KinematicExecutor, PhysicsExecutor, _where, prepared_executor)
from vimajax.policy import Obs, Policy, PromptObs
from vimajax.taskset import GROUPED_MIN_BATCH, SAMPLER_CHUNK, TaskSet, make_sampler  # noqa: F401
from vimajax.tasks import TaskError
from vimajax.tasks import base
from vimajax.tasks.base import Action, Episode, TASK_NAMES  # noqa: F401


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
  ONE env and vmapped here; only the executor takes the batch (see `vimajax.executors`). Env b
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


def make_rollout(taskset: TaskSet, policy: Policy, executor, *, observer=None,
                 include_oracle_goals: bool = False):
  """The batched rollout, compiled once per batch shape: (episodes [B], prompts [B] or None,
  keys [B]) -> Records [B]."""
  executor = prepared_executor(taskset, executor)
  return jax.jit(functools.partial(batched_rollout, taskset, policy, executor, observer=observer,
                                   include_oracle_goals=include_oracle_goals))
