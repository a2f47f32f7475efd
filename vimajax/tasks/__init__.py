"""The 17 VIMA-Bench tasks: registry, core types and partitions.

`TASKS` maps a task name to a `Task` (its module's functions); `ALL_TASKS` lists the 17 names in
paper order (`Episode.task_id` indexes it). A task module `vimajax/tasks/<name>.py` provides:

  NAME, EE                     its name (an ALL_TASKS entry) and end effector
  Config, default_config()     a frozen dataclass (pools as tuples of names, pos_eps, ...)
  sample(key, cfg) -> Episode  pure JAX on one env (vmap for a batch)
  init_state(episode) -> TaskState
  evaluate(episode, state, obj_pos [S,3], obj_quat [S,4] wxyz, include_oracle_goals)
      -> (state, success, failure)
  oracle(key, episode, state, obj_pos, obj_quat) -> Action
  prompt(episode) -> str       host side, one numpy episode

Modules are found by name: adding `vimajax/tasks/<name>.py` for a name of ALL_TASKS registers it.
Every task shares the pytree types of `base`, so `evaluate_any` / `oracle_any` / `init_state_any`
dispatch per env on `Episode.task_id` and one compiled rollout serves a mixed-task batch.
"""
from __future__ import annotations

import dataclasses
import importlib
from types import ModuleType
from typing import Callable

import jax
import jax.numpy as jnp

from vimajax.numerics import full_precision
from vimajax.tasks import base
from vimajax.tasks.base import (Action, Episode, Goals, PromptSpec, TaskError, TaskState,
                                TASK_NAMES, clip_action, MAX_GOALS)

ALL_TASKS: tuple[str, ...] = TASK_NAMES


@dataclasses.dataclass(frozen=True)
class Task:
  name: str
  task_id: int
  module: ModuleType
  ee: int
  default_config: Callable
  sample: Callable
  init_state: Callable
  evaluate: Callable
  oracle: Callable
  prompt: Callable


def _load(name: str):
  full = f"vimajax.tasks.{name}"
  try:
    m = importlib.import_module(full)
  except ModuleNotFoundError as e:
    if e.name == full:
      return None  # not written yet
    raise
  if m.NAME != name:
    raise TaskError(f"module {full} declares NAME={m.NAME!r}")
  fp = full_precision  # geometry in success rules and oracles at float32, also on GPUs
  return Task(name=name, task_id=ALL_TASKS.index(name), module=m, ee=m.EE,
              default_config=m.default_config, sample=fp(m.sample), init_state=fp(m.init_state),
              evaluate=fp(m.evaluate), oracle=fp(m.oracle), prompt=m.prompt)


TASKS: dict[str, Task] = {n: t for n in ALL_TASKS if (t := _load(n)) is not None}


def get_task(name: str) -> Task:
  """The registry entry of `name`; ValueError (TaskError) listing the valid names otherwise."""
  if name not in ALL_TASKS:
    raise TaskError(f"unknown task {name!r}; valid tasks: {', '.join(ALL_TASKS)}")
  if name not in TASKS:
    raise TaskError(f"task {name!r} is not implemented yet; implemented: {', '.join(TASKS)}")
  return TASKS[name]


def _unimplemented(fn_name: str):
  """Branch for a task without a module: a mixed batch holding it fails loudly (failure = True)."""
  if fn_name == "evaluate":
    return lambda ep, st, pos, quat, inc: (st, jnp.asarray(False), jnp.asarray(True))
  if fn_name == "oracle":
    return lambda key, ep, st, pos, quat: base.place_action(
        pos[0, :2], pos[0, :2], 0.0, pos[0, :2], 0.0)
  return base.init_state


def _switch(fn_name: str, task_id, *args):
  branches = [getattr(TASKS[n], fn_name) if n in TASKS else _unimplemented(fn_name)
              for n in ALL_TASKS]
  return jax.lax.switch(task_id, branches, *args)


def init_state_any(episode: Episode) -> TaskState:
  """`init_state` of each env's own task (dispatch on `episode.task_id`)."""
  return _switch("init_state", episode.task_id, episode)


def evaluate_any(episode: Episode, state: TaskState, obj_pos, obj_quat, include_oracle_goals):
  """`evaluate` of each env's own task, for mixed-task batches (one compiled rollout serves them).

  Under vmap `lax.switch` runs every branch and selects, so every task's evaluate is in the program;
  an env whose task has no module yet reports failure."""
  return _switch("evaluate", episode.task_id, episode, state, obj_pos, obj_quat,
                 jnp.asarray(include_oracle_goals))


def oracle_any(key, episode: Episode, state: TaskState, obj_pos, obj_quat) -> Action:
  """`oracle` of each env's own task (dispatch on `episode.task_id`)."""
  return _switch("oracle", episode.task_id, key, episode, state, obj_pos, obj_quat)


from vimajax.tasks.partitions import LEVELS, PARTITIONS, episode_key, task_config  # noqa: E402

__all__ = ["ALL_TASKS", "TASKS", "Task", "get_task", "Episode", "Goals", "PromptSpec",
           "TaskState", "Action", "clip_action", "TaskError", "MAX_GOALS", "LEVELS", "PARTITIONS",
           "episode_key", "task_config", "init_state_any", "evaluate_any", "oracle_any"]
