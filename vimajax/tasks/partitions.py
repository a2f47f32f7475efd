"""Partitions (spec §5): train and the evaluation levels L1-L4, and seeds as data.

`PARTITIONS[level][task]` holds the task's keyword overrides (pools as tuples of names, keyed by
the `Config` field names `possible_dragged_obj`, `possible_base_obj`, `possible_dragged_obj_texture`,
`possible_base_obj_texture`); a task missing from a level is not part of it, and an empty dict
means all code defaults. `task_config(task, level)` applies them to `default_config()`;
`pool_ids` resolves them to index arrays. L1 is byte-identical to train (new seeds only).
"""
from __future__ import annotations

import dataclasses

import jax
import numpy as np

from vimajax.assets import encyclopedia as enc
from vimajax.tasks.base import TASK_NAMES, TaskError

LEVELS: tuple[str, ...] = ("train", "L1", "L2", "L3", "L4")
LEVEL_FILES = {"train": "train", "L1": "placement_generalization",
               "L2": "combinatorial_generalization", "L3": "novel_object_generalization",
               "L4": "novel_task_generalization"}

_D, _B = "possible_dragged_obj", "possible_base_obj"
_DT, _BT = "possible_dragged_obj_texture", "possible_base_obj_texture"


def _seen(s1, s2, s1_dark):
  """The train block (s1 = dragged textures, s2 = base textures); L2 passes them swapped."""
  both = lambda d, b=enc.SEEN_BASE: {_D: d, _B: b, _DT: s1, _BT: s2}
  drag = lambda d: {_D: d, _DT: s1}
  return {
      "visual_manipulation": both(enc.SEEN_DRAGGED),
      "scene_understanding": both(enc.SEEN_DRAGGED),
      "rotate": drag(enc.ROTATE_SEEN),
      "rearrange": drag(enc.SEEN_DRAGGED),
      "rearrange_then_restore": drag(enc.SEEN_DRAGGED),
      "novel_adj": {_D: enc.NOVEL_ADJ_SEEN_DRAGGED, _B: enc.SEEN_BASE, _DT: s1_dark, _BT: s2},
      "novel_noun": both(enc.SEEN_DRAGGED),
      "twist": drag(enc.ROTATE_SEEN),
      "follow_order": drag(enc.SEEN_DRAGGED),
      "sweep_without_exceeding": {_DT: s1, _BT: s2},
      "same_shape": both(enc.SAME_SHAPE_SEEN_DRAGGED),
      "manipulate_old_neighbor": both(enc.SEEN_DRAGGED),
      "pick_in_order_then_restore": both(enc.SEEN_DRAGGED),
  }


_NOVEL = {
    "visual_manipulation": {_D: enc.NOVEL_DRAGGED, _B: enc.NOVEL_BASE},
    "scene_understanding": {_D: enc.NOVEL_DRAGGED, _B: enc.NOVEL_BASE},
    "rotate": {_D: enc.ROTATE_NOVEL},
    "rearrange": {_D: enc.NOVEL_DRAGGED},
    "rearrange_then_restore": {_D: enc.NOVEL_DRAGGED},
    "novel_adj": {_D: enc.NOVEL_DRAGGED, _B: enc.NOVEL_BASE},
    "novel_noun": {_D: enc.NOVEL_DRAGGED, _B: enc.NOVEL_BASE},
    "twist": {_D: enc.ROTATE_NOVEL},
    "follow_order": {_D: enc.NOVEL_DRAGGED},
    "same_shape": {_D: enc.SAME_SHAPE_NOVEL_DRAGGED, _B: enc.NOVEL_BASE},
    "manipulate_old_neighbor": {_D: enc.NOVEL_DRAGGED, _B: enc.NOVEL_BASE},
    "pick_in_order_then_restore": {_D: enc.NOVEL_DRAGGED, _B: enc.NOVEL_BASE_PICK_IN_ORDER},
}

_TRAIN = _seen(enc.COLOR_SET_1, enc.COLOR_SET_2, enc.COLOR_SET_1_WITH_DARK)
_L2 = _seen(enc.COLOR_SET_2, enc.COLOR_SET_1, enc.COLOR_SUBSET_1_WITH_DARK)
PARTITIONS: dict[str, dict[str, dict]] = {
    "train": _TRAIN,
    "L1": {k: dict(v) for k, v in _TRAIN.items()},
    "L2": _L2,
    "L3": _NOVEL,
    "L4": {n: {} for n in ("sweep_without_touching", "novel_adj_and_noun", "follow_motion",
                           "same_texture")},
}
# Paper order inside every level.
PARTITIONS = {lv: {t: p[t] for t in TASK_NAMES if t in p} for lv, p in PARTITIONS.items()}


def check_level(level: str) -> str:
  if level not in LEVELS:
    raise TaskError(f"unknown level {level!r}; valid levels: {', '.join(LEVELS)}")
  return level


def level_kwargs(task: str, level: str) -> dict:
  """The overrides of `task` in `level`; errors name the valid levels / the level's tasks."""
  tasks = PARTITIONS[check_level(level)]
  if task not in tasks:
    if task not in TASK_NAMES:
      raise TaskError(f"unknown task {task!r}; valid tasks: {', '.join(TASK_NAMES)}")
    raise TaskError(f"task {task!r} is not part of level {level}; its tasks: {', '.join(tasks)}")
  return tasks[task]


def task_config(task: str, level: str):
  """`default_config()` of `task` with the pools of `level` applied."""
  from vimajax.tasks import get_task
  cfg = get_task(task).default_config()
  kw = level_kwargs(task, level)
  fields = {f.name for f in dataclasses.fields(cfg)}
  bad = sorted(set(kw) - fields)
  if bad:
    raise TaskError(f"{task} Config lacks fields {bad}; it has: {', '.join(sorted(fields))}")
  return dataclasses.replace(cfg, **kw)


def pool_ids(task: str, level: str) -> dict[str, np.ndarray]:
  """The level's pools of `task` as OBJECTS / TEXTURES index arrays (only the overridden ones)."""
  out = {}
  for k, names in level_kwargs(task, level).items():
    out[k] = np.asarray(enc.texture_ids(names) if k.endswith("texture") else enc.object_ids(names),
                        np.int32)
  return out


def episode_key(task: str, level: str, index, seed: int = 0):
  """The PRNG key of episode `index` of (task, level): fold_in of the task id, level id and index
  into `jax.random.PRNGKey(seed)`. Store the index (and seed) to regenerate an episode exactly."""
  if task not in TASK_NAMES:
    raise TaskError(f"unknown task {task!r}; valid tasks: {', '.join(TASK_NAMES)}")
  key = jax.random.PRNGKey(seed)
  key = jax.random.fold_in(key, TASK_NAMES.index(task))
  key = jax.random.fold_in(key, LEVELS.index(check_level(level)))
  return jax.random.fold_in(key, index)
