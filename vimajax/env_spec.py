"""VIMA-Bench's interface conventions (vima-bench §0.2, §8-§9) as data: task names and registry
keys, partitions, the action space and its validation, and the errors of the VIMA-compatible API
(`vimajax.env`, which re-exports all of this)."""
from __future__ import annotations

import dataclasses

import numpy as np

from vimajax.tasks import ALL_TASKS, PARTITIONS
from vimajax.tasks.base import WORKSPACE_HIGH, WORKSPACE_LOW
from vimajax.tasks.partitions import LEVEL_FILES

VIEWS = ("front", "top")
MODALITIES = ("rgb", "segm")
BACKENDS = ("auto", "jax", "warp")
EXECUTORS = ("auto", "physics", "kinematic")
ACTION_KEYS = ("pose0_position", "pose0_rotation", "pose1_position", "pose1_rotation")
POS_LOW, POS_HIGH = np.float32(WORKSPACE_LOW), np.float32(WORKSPACE_HIGH)
GROUPS = {"instruction_following": ALL_TASKS[0:3], "rearrangement": ALL_TASKS[3:4],
          "novel_concept_grounding": ALL_TASKS[5:9], "one_shot_imitation": ALL_TASKS[9:11],
          "constraint_satisfaction": ALL_TASKS[11:13], "require_reasoning": ALL_TASKS[13:15],
          "require_memory": (ALL_TASKS[4], ALL_TASKS[15], ALL_TASKS[16])}
REGISTRY_KEYS = {f"{g}/{t}": t for g, ts in GROUPS.items() for t in ts}  # §0.2 group/name keys

ALL_PARTITIONS = tuple(LEVEL_FILES[lv] for lv in ("L1", "L2", "L3", "L4"))
PARTITION_TO_SPECS = {"train": {t: dict(kw) for t, kw in PARTITIONS["train"].items()},
                      "test": {LEVEL_FILES[lv]: {t: dict(kw) for t, kw in PARTITIONS[lv].items()}
                               for lv in ("L1", "L2", "L3", "L4")}}


class EnvError(ValueError):
  """Base class of the errors of the VIMA-compatible API."""


class UnknownTaskError(EnvError):
  pass


class UnknownPartitionError(EnvError):
  pass


class ActionError(EnvError):
  """A malformed action dict (keys, shapes, dtype, bounds)."""


class SamplingError(EnvError):
  """The task's sampler found no valid scene for this seed (VIMA raises ValueError from reset)."""


def resolve_task(name: str) -> str:
  """A short task name or a §0.2 registry key ("group/name") -> the short name."""
  if name in ALL_TASKS:
    return name
  if name in REGISTRY_KEYS:
    return REGISTRY_KEYS[name]
  raise UnknownTaskError(f"unknown task {name!r}; valid tasks: {', '.join(ALL_TASKS)} "
                         f"(or their registry keys group/name)")


def partition_level(partition: str) -> str:
  """"train", a VIMA partition name (ALL_PARTITIONS) or L1..L4 -> the vimajax level name."""
  lv = {v: k for k, v in LEVEL_FILES.items()}.get(partition, partition)
  if lv not in PARTITIONS:
    raise UnknownPartitionError(f"unknown partition {partition!r}; valid: train, "
                                f"{', '.join(ALL_PARTITIONS)} (or L1..L4)")
  return lv


def partition_kwargs(partition: str, task: str) -> dict:
  """`PARTITION_TO_SPECS` lookup: partition "train", one of ALL_PARTITIONS or L1..L4."""
  task = resolve_task(task)
  lv = partition_level(partition)
  if task not in PARTITIONS[lv]:
    raise UnknownPartitionError(f"task {task!r} is not part of {partition}; its tasks: "
                                f"{', '.join(PARTITIONS[lv])}")
  return dict(PARTITIONS[lv][task])


@dataclasses.dataclass(frozen=True)
class Box:
  """A gym.spaces.Box look-alike (float32)."""
  low: np.ndarray
  high: np.ndarray

  @property
  def shape(self):
    return self.low.shape

  dtype = np.dtype(np.float32)

  def contains(self, x) -> bool:
    x = np.asarray(x)
    return x.shape == self.shape and bool(np.all((x >= self.low) & (x <= self.high)))

  def sample(self, rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(self.low, self.high).astype(np.float32)


ACTION_SPACE = {"pose0_position": Box(POS_LOW, POS_HIGH),
                "pose0_rotation": Box(-np.ones(4, np.float32), np.ones(4, np.float32)),
                "pose1_position": Box(POS_LOW, POS_HIGH),
                "pose1_rotation": Box(-np.ones(4, np.float32), np.ones(4, np.float32))}


def validate_action(action, batch: int | None = None) -> dict:
  """§9.4: exactly the 4 keys; arrays of shape (2,)/(4,) (with a leading `batch` axis when given)
  whose dtype casts safely to float32 (float64 rejected; lists converted); inside the bounds."""
  if not isinstance(action, dict):
    raise ActionError(f"an action is a dict with keys {list(ACTION_KEYS)}, got {type(action)}")
  missing = [k for k in ACTION_KEYS if k not in action]
  extra = sorted(set(action) - set(ACTION_KEYS))
  if missing or extra:
    raise ActionError(f"action keys must be exactly {list(ACTION_KEYS)}; missing {missing}, "
                      f"unexpected {extra}")
  out = {}
  for k in ACTION_KEYS:
    v, space = action[k], ACTION_SPACE[k]
    if isinstance(v, (list, tuple)):
      v = np.asarray(v, np.float32)
    v = np.asarray(v)
    if not np.can_cast(v.dtype, np.float32, "safe"):
      raise ActionError(f"{k} has dtype {v.dtype}, which does not cast safely to float32 "
                        f"(VIMA-Bench rejects float64 too): pass .astype(np.float32)")
    want = space.shape if batch is None else (batch,) + space.shape
    if v.shape != want:
      raise ActionError(f"{k} must have shape {want}, got {v.shape}")
    v = v.astype(np.float32)
    if not np.all(np.isfinite(v)) or np.any(v < space.low) or np.any(v > space.high):
      raise ActionError(f"{k}={v.tolist()} is outside the bounds [{space.low.tolist()}, "
                        f"{space.high.tolist()}] (VIMA harnesses clip first)")
    out[k] = v
  return out
