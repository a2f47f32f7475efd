"""Core types of the VIMA-Bench tasks (spec §6), written for ONE env.

Every task produces the same pytree types, so a batch may mix tasks and one compiled rollout serves
it (dispatch on `Episode.task_id` with `lax.switch`):

* `Episode`  what `sample` draws: the `Layout`, the goals as fixed slots (`Goals`, `MAX_GOALS`), the
  distractor mask, task parameters as integers/floats, the prompt (`PromptSpec`) and an `ok` flag.
* `TaskState` what `evaluate` carries between steps: remaining goals, removal counter, step count
  and a few latched flags.
* `Action`   the VIMA action (positions xy, quaternions xyzw), consumed by the primitives.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vimajax.assets import encyclopedia as enc
from vimajax.layout import Layout

# The 17 tasks in paper order; `Episode.task_id` indexes this tuple.
TASK_NAMES: tuple[str, ...] = (
    "visual_manipulation", "scene_understanding", "rotate", "rearrange", "rearrange_then_restore",
    "novel_adj", "novel_noun", "novel_adj_and_noun", "twist", "follow_motion", "follow_order",
    "sweep_without_exceeding", "sweep_without_touching", "same_texture", "same_shape",
    "manipulate_old_neighbor", "pick_in_order_then_restore")

MAX_GOALS = 8  # task 05 with 3 objects: 3 rearrange + 3 restore (+2 oracle-only when n = 1)
MAX_PLACEHOLDERS = 8  # task 06/08: 6 demo images + dragged_obj + base_obj
NUM_WORDS = 8  # integer-coded text choices of a prompt (meaning defined per task)
NUM_PARAMS = 8  # integer / float task parameters (meaning defined per task)
NUM_FLAGS = 4  # latched booleans in TaskState (meaning defined per task)

POSE, ZONE = 0, 1  # goal metric (§6.1)
ROT_EPS = math.radians(15.0)
WORKSPACE_LOW = (0.25, -0.5)
WORKSPACE_HIGH = (0.75, 0.5)


class TaskError(ValueError):
  """Bad task, level or configuration (raised at construction, never inside a trace)."""


@struct.dataclass
class Goals:
  """Ordered goal slots (§6.1); every goal has one object and one target. Shapes for one env."""

  obj: jnp.ndarray  # int32 [G] object slot
  pos: jnp.ndarray  # float32 [G, 3] target (VIMA reference point; zone centre for ZONE)
  yaw: jnp.ndarray  # float32 [G] target yaw (the container's yaw in position-only tasks)
  symmetry: jnp.ndarray  # float32 [G] 0: position only, else the object's symmetry (§6.1)
  oracle_only: jnp.ndarray  # bool [G] steps agents need not do (tasks 04/05)
  valid: jnp.ndarray  # bool [G] slot holds a goal
  kind: jnp.ndarray  # int32 [G] POSE or ZONE
  zone_half: jnp.ndarray  # float32 [G, 2] half extents of a ZONE goal in its yaw frame

  @classmethod
  def empty(cls, num: int = MAX_GOALS) -> "Goals":
    return cls(obj=jnp.zeros((num,), jnp.int32), pos=jnp.zeros((num, 3), jnp.float32),
               yaw=jnp.zeros((num,), jnp.float32), symmetry=jnp.zeros((num,), jnp.float32),
               oracle_only=jnp.zeros((num,), bool), valid=jnp.zeros((num,), bool),
               kind=jnp.zeros((num,), jnp.int32), zone_half=jnp.zeros((num, 2), jnp.float32))

  def set(self, i: int, obj, pos, yaw, symmetry=0.0, valid=True, oracle_only=False) -> "Goals":
    """A copy with POSE goal slot `i` (static int) filled; pos is [2] or [3]."""
    pos = jnp.asarray(pos, jnp.float32)
    pos = jnp.concatenate([pos, jnp.zeros((3 - pos.shape[0],), jnp.float32)])
    return self.replace(
        obj=self.obj.at[i].set(obj), pos=self.pos.at[i].set(pos), yaw=self.yaw.at[i].set(yaw),
        symmetry=self.symmetry.at[i].set(symmetry), oracle_only=self.oracle_only.at[i].set(
            oracle_only), valid=self.valid.at[i].set(valid), kind=self.kind.at[i].set(POSE))


@struct.dataclass
class PromptSpec:
  """The prompt as integer-coded choices plus one Layout per image placeholder (see prompts.py)."""

  words: jnp.ndarray  # int32 [NUM_WORDS] text choices, meaning per task (-1 unused)
  names: jnp.ndarray  # int32 [P] index into prompts.PLACEHOLDER_NAMES, -1 = empty slot
  kind: jnp.ndarray  # int32 [P] prompts.NONE / OBJECT / SCENE
  layout: Layout  # [P, S] per placeholder: object image = slot 0 only; scene image = its objects


@struct.dataclass
class Episode:
  """One sampled episode. Shapes for one env; `jax.vmap(sample)` adds a leading batch axis."""

  task_id: jnp.ndarray  # int32 [] index into TASK_NAMES
  key_data: jnp.ndarray  # uint32 [2] the raw key the episode was sampled from (regenerates it)
  layout: Layout  # the workspace at reset
  sample_size: jnp.ndarray  # float32 [S, 3] §3.1 sampled size x scaling (placement, keep-apart)
  goals: Goals
  distractor: jnp.ndarray  # bool [S] distractor objects of §6.3
  pos_eps: jnp.ndarray  # float32 [] position tolerance
  params: jnp.ndarray  # int32 [NUM_PARAMS] task parameters (angle, counts, ...), per task
  fparams: jnp.ndarray  # float32 [NUM_PARAMS] float task parameters, per task
  prompt: PromptSpec
  ok: jnp.ndarray  # bool [] False when sampling failed (the harness moves to the next seed)


@struct.dataclass
class TaskState:
  """What `evaluate` carries between steps. Shapes for one env."""

  remaining: jnp.ndarray  # bool [G] goals not yet removed (achieved goals never come back)
  n_removed: jnp.ndarray  # int32 [] goals removed so far (oracle-only ones included)
  num_steps: jnp.ndarray  # int32 [] evaluate calls so far
  flags: jnp.ndarray  # bool [NUM_FLAGS] latched per-task flags (e.g. a sweep constraint hit)


def init_state(episode: Episode) -> TaskState:
  return TaskState(remaining=episode.goals.valid, n_removed=jnp.zeros((), jnp.int32),
                   num_steps=jnp.zeros((), jnp.int32), flags=jnp.zeros((NUM_FLAGS,), bool))


@struct.dataclass
class Action:
  """VIMA action (§1.5); quaternions are (x, y, z, w). Shapes for one env."""

  pose0_position: jnp.ndarray  # float32 [2]
  pose0_rotation: jnp.ndarray  # float32 [4]
  pose1_position: jnp.ndarray  # float32 [2]
  pose1_rotation: jnp.ndarray  # float32 [4]


def clip_action(a: Action) -> Action:
  """Clip to the action-space bounds, as the data generator and the VIMA evaluation do."""
  lo, hi = jnp.asarray(WORKSPACE_LOW), jnp.asarray(WORKSPACE_HIGH)
  return Action(jnp.clip(a.pose0_position, lo, hi), jnp.clip(a.pose0_rotation, -1.0, 1.0),
                jnp.clip(a.pose1_position, lo, hi), jnp.clip(a.pose1_rotation, -1.0, 1.0))


def make_episode(task_name: str, key, scene, goals: Goals, distractor, pos_eps, prompt: PromptSpec,
                 params=(), fparams=(), ok=True) -> Episode:
  """Assemble an Episode from a placement.Scene; params/fparams are padded to NUM_PARAMS."""
  p = jnp.zeros((NUM_PARAMS,), jnp.int32)
  for i, x in enumerate(params):
    p = p.at[i].set(jnp.asarray(x, jnp.int32))
  f = jnp.zeros((NUM_PARAMS,), jnp.float32)
  for i, x in enumerate(fparams):
    f = f.at[i].set(jnp.asarray(x, jnp.float32))
  data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
  return Episode(task_id=jnp.asarray(TASK_NAMES.index(task_name), jnp.int32),
                 key_data=jnp.asarray(data, jnp.uint32), layout=scene.layout(),
                 sample_size=scene.sample_size, goals=goals,
                 distractor=jnp.asarray(distractor, bool) & scene.active,
                 pos_eps=jnp.asarray(pos_eps, jnp.float32), params=p, fparams=f, prompt=prompt,
                 ok=scene.ok & jnp.asarray(ok))


def ids(names) -> np.ndarray:
  """int32 OBJECTS indices of a tuple of prompt names (errors list the valid names)."""
  return np.asarray(enc.object_ids(tuple(names)), np.int32)


def tex_ids(names) -> np.ndarray:
  """int32 TEXTURES indices of a tuple of texture names (errors list the valid names)."""
  return np.asarray(enc.texture_ids(tuple(names)), np.int32)
