"""`TaskSet`, the tasks of one rollout batch with their level configs, dispatched by `lax.switch`
on `episode.task_id` (see `vimajax.rollout`, which re-exports this module's names), and
`make_sampler`, its batched episode sampler (mixed, or grouped task by task)."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from vimajax.tasks import TaskError, get_task, task_config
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


GROUPED_MIN_BATCH = 256  # batches from this size sample task by task (`make_sampler`)
SAMPLER_CHUNK = 256  # envs per call of a task's sampler for callers whose task mix varies per batch


def make_sampler(taskset: TaskSet, grouped: bool | None = None, chunk: int | None = None):
  """keys [B] (typed or raw uint32 [B, 2]), task_ids int [B] (host values) -> Episode [B].

  Mixed: jit(vmap(taskset.sample)). Under vmap the task switch becomes a select, so every env runs
  EVERY task's sampler, rejection loops included. Grouped: each task's envs go through that task's
  own jit(vmap(sample)) (batch padded to a power of two, so few programs), then back into request
  order: the same episodes, bit for bit (tests/test_rollout.py); on the CPU 5.3x faster for 52
  envs of the 13 train tasks (0.21 -> 0.04 s), for more compiles (13 small programs vs one).
  grouped None: grouped from GROUPED_MIN_BATCH envs (the GPU's batches), mixed below (tests).
  chunk: each task's envs go through its program in calls of exactly `chunk` envs (the last one
  padded), so a run compiles each task's program once; None: one call per task, padded to the next
  power of two, which compiles anew whenever a task's share of a batch crosses a power of two
  (H100, 13 train tasks: 28 s of sampling per 2048-episode gen batch, nearly all compiles)."""
  if chunk is not None and chunk < 1:
    raise ValueError(f"chunk must be a positive number of envs, got {chunk}")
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
    out = None
    for b in np.unique(branch):
      members = np.flatnonzero(branch == b)
      step = chunk or 1 << int(len(members) - 1).bit_length()
      for s in range(0, len(members), step):
        idx = members[s:s + step]
        pad = np.concatenate([idx, np.repeat(idx[-1:], step - len(idx))])
        part = own[int(b)](keys[pad])
        if out is None:
          out = _empty_rows(part, n + 1)
        # each part's rows go to their places in request order; the padding to a spare last row
        rows = np.concatenate([idx, np.full(step - len(idx), n)]).astype(np.int32)
        out = _put_rows(out, part, rows)
    return _drop_last_row(out)

  return sample


@functools.partial(jax.jit, static_argnums=(1,))
def _empty_rows(like, n: int):
  return jax.tree.map(lambda x: jnp.zeros((n,) + x.shape[1:], x.dtype), like)


@functools.partial(jax.jit, donate_argnums=(0,))
def _put_rows(out, part, rows):
  """One program per (batch, part) shape, whatever the task mix: the eager slice, concatenate and
  gather of every Episode leaf it replaces compiled anew for each new mix (CPU, 3 tasks x 256
  envs: 1.6 s per call)."""
  return jax.tree.map(lambda o, p: o.at[rows].set(p), out, part)


@jax.jit
def _drop_last_row(out):
  return jax.tree.map(lambda x: x[:-1], out)
