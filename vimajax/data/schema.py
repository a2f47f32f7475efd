"""The demonstration episode: field names, per-episode shapes and dtypes, all from config ints.

Every episode is stored padded to static maxima (`DataConfig`), so a shard is one fixed-shape array
per field with a leading episode axis. Field groups ("axis" of `FieldSpec`):
* "frame"  : leading axis T_MAX + 1 (observations incl. the final state), valid up to num_steps + 1;
* "step"   : leading axis T_MAX (actions and per-step flags), valid up to num_steps;
* "asset"  : leading axis MAX_ASSETS (prompt placeholders), valid up to num_assets;
* "piece"  : leading axis MAX_PIECES (prompt layout), valid up to num_pieces;
* "static" : per episode.
Views are always (front, top) in that order; images are HWC uint8 (128 x 256).

Also here: the vocabularies stored as small ints (task names in spec §0.2 order, partitions,
the 42 placeholder names of policy spec §2.3) and the action discretisation of policy spec §7.2.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from vimajax.layout import MAX_OBJECTS

# Spec vima-bench §0.2, paper order 01..17; task_id = position in this tuple.
TASK_NAMES = (
    "visual_manipulation", "scene_understanding", "rotate", "rearrange", "rearrange_then_restore",
    "novel_adj", "novel_noun", "novel_adj_and_noun", "twist", "follow_motion", "follow_order",
    "sweep_without_exceeding", "sweep_without_touching", "same_texture", "same_shape",
    "manipulate_old_neighbor", "pick_in_order_then_restore",
)
HELD_OUT_TASKS = ("novel_adj_and_noun", "follow_motion", "sweep_without_touching", "same_texture")
TRAIN_TASKS = tuple(t for t in TASK_NAMES if t not in HELD_OUT_TASKS)
# Spec vima-bench §5.2: partition -> its tasks.
PARTITION_TASKS = {
    "train": TRAIN_TASKS,
    "placement_generalization": TRAIN_TASKS,
    "combinatorial_generalization": TRAIN_TASKS,
    "novel_object_generalization": tuple(t for t in TRAIN_TASKS if t != "sweep_without_exceeding"),
    "novel_task_generalization": tuple(t for t in TASK_NAMES if t in HELD_OUT_TASKS),
}
PARTITIONS = tuple(PARTITION_TASKS)
PARTITION_ALIASES = {"L1": "placement_generalization", "L2": "combinatorial_generalization",
                     "L3": "novel_object_generalization", "L4": "novel_task_generalization"}
# partition_id = index in PARTITIONS = index of the level in vimajax.tasks.LEVELS (same order)
PARTITION_LEVELS = {"train": "train", **{v: k for k, v in PARTITION_ALIASES.items()}}
# Spec vima-bench §6.8 / §10: oracle_max_steps per task.
ORACLE_MAX_STEPS = dict(zip(TASK_NAMES, (3, 3, 3, 5, 8, 3, 3, 3, 5, 2, 4, 8, 14, 4, 4, 4, 4)))

# Policy spec §2.3: the 42 placeholder names; asset_name = position in this tuple.
PLACEHOLDER_NAMES = (
    ("base_obj", "base_obj_1", "base_obj_2", "dragged_obj")
    + tuple(f"dragged_obj_{i}" for i in range(1, 6))
    + ("swept_obj", "bounds", "constraint", "scene")
    + tuple(f"demo_blicker_obj_{i}" for i in range(1, 4))
    + tuple(f"demo_less_blicker_obj_{i}" for i in range(1, 4))
    + ("start_scene", "end_scene")
    + tuple(f"before_twist_{i}" for i in range(1, 4)) + tuple(f"after_twist_{i}" for i in range(1, 4))
    + tuple(f"frame_{i}" for i in range(7)) + ("ring", "hanoi_stand")
    + tuple(f"start_scene_{i}" for i in range(1, 4)) + tuple(f"end_scene_{i}" for i in range(1, 4))
)
assert len(PLACEHOLDER_NAMES) == 42
ASSET_NONE, ASSET_OBJECT, ASSET_SCENE = 0, 1, 2  # = vimajax.tasks.prompts NONE, OBJECT, SCENE
PIECE_PAD, PIECE_TEXT, PIECE_IMAGE = -1, 0, 1
VIEWS = ("front", "top")

# Policy spec §7.2: action keys (sorted), components, bins and bounds.
ACTION_KEYS = ("pose0_position", "pose0_rotation", "pose1_position", "pose1_rotation")
ACTION_DIMS = {"pose0_position": 2, "pose0_rotation": 4, "pose1_position": 2, "pose1_rotation": 4}
ACTION_BINS = (50, 100, 50, 50, 50, 50, 50, 100, 50, 50, 50, 50)  # the 12 heads, key order above
POSITION_LOW = np.array([0.25, -0.5], np.float32)
POSITION_HIGH = np.array([0.75, 0.5], np.float32)


class SchemaError(ValueError):
  """An episode or config does not fit the schema."""


@dataclasses.dataclass(frozen=True)
class DataConfig:
  """Static maxima of the stored episode (every shape derives from these ints)."""
  t_max: int = 16  # max actions per episode (largest oracle_max_steps is 14); frames = t_max + 1
  max_objects: int = MAX_OBJECTS  # object slots per scene, vimajax.layout
  max_assets: int = 8  # prompt placeholders (task 06 uses 8)
  max_pieces: int = 24  # prompt pieces (text and image) after splitting
  max_prompt_bytes: int = 512  # UTF-8 bytes of the prompt string
  height: int = 128
  width: int = 256
  crop: int = 32  # object crop side (policy spec §3.3)
  store_rgb: bool = True  # store per-step RGB frames (crops are always stored)

  def to_json(self) -> dict:
    return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class FieldSpec:
  shape: tuple[int, ...]  # per episode
  dtype: str
  axis: str  # "frame" | "step" | "asset" | "piece" | "static"
  doc: str


def field_specs(cfg: DataConfig = DataConfig()) -> dict[str, FieldSpec]:
  """All stored fields, in storage order. Shapes are per episode (no leading episode axis)."""
  T, F, S, P, L = cfg.t_max, cfg.t_max + 1, cfg.max_objects, cfg.max_assets, cfg.max_pieces
  H, W, C, V = cfg.height, cfg.width, cfg.crop, len(VIEWS)
  f = FieldSpec
  specs = {
      # identity: an episode is a pure function of (task_id, partition_id, seed, attempt)
      "task_id": f((), "int16", "static", "index into TASK_NAMES"),
      "partition_id": f((), "int8", "static", "index into PARTITIONS"),
      "seed": f((), "int64", "static", "generation base seed"),
      "attempt": f((), "int64", "static", "episode index in the task's attempt stream (failures included)"),
      "success_index": f((), "int32", "static", "k: this is the task's k-th successful attempt"),
      "success": f((), "bool", "static", "episode success"),
      "num_steps": f((), "int16", "static", "actions taken; frames = num_steps + 1"),
      # prompt
      "prompt_bytes": f((cfg.max_prompt_bytes,), "uint8", "static", "UTF-8 prompt, zero padded"),
      "prompt_len": f((), "int16", "static", "bytes used in prompt_bytes"),
      "num_pieces": f((), "int8", "static", "pieces used"),
      "piece_kind": f((L,), "int8", "piece", "PIECE_TEXT / PIECE_IMAGE / PIECE_PAD"),
      "piece_start": f((L,), "int16", "piece", "byte offset of the piece (image: at its '{')"),
      "piece_end": f((L,), "int16", "piece", "byte end (exclusive; image: after its '}')"),
      "piece_asset": f((L,), "int8", "piece", "asset slot of an image piece, else -1"),
      # prompt assets (one slot per distinct placeholder, in order of first use)
      "num_assets": f((), "int8", "static", "asset slots used"),
      "asset_name": f((P,), "int8", "asset", "index into PLACEHOLDER_NAMES, -1 pad"),
      "asset_type": f((P,), "int8", "asset", "ASSET_OBJECT / ASSET_SCENE, ASSET_NONE pad"),
      "asset_rgb": f((P, V, H, W, 3), "uint8", "asset", "asset image per view"),
      "asset_seg": f((P, V, H, W), "uint8", "asset", "asset segmentation per view"),
      "asset_obj_ids": f((P, S), "int16", "asset", "segmentation ids of the asset's objects, -1 pad"),
      "asset_bbox": f((P, V, S, 4), "int16", "asset", "[x_c, y_c, h, w] per object slot (objects.py)"),
      "asset_crop": f((P, V, S, C, C, 3), "uint8", "asset", "32x32 object crops"),
      "asset_obj_mask": f((P, V, S), "bool", "asset", "slot holds a visible object"),
      "asset_obj_index": f((P, V, S), "int8", "asset", "position in asset_obj_ids, -1 pad"),
      # observations (frames 0..num_steps)
      "rgb": f((F, V, H, W, 3), "uint8", "frame", "RGB per view (absent when store_rgb is off)"),
      "seg": f((F, V, H, W), "uint8", "frame", "segmentation (vimajax.layout seg ids)"),
      "ee": f((), "int8", "static", "end effector: 0 suction, 1 spatula"),
      "obj_bbox": f((F, V, S, 4), "int16", "frame", "[x_c, y_c, h, w]; visible objects first"),
      "obj_crop": f((F, V, S, C, C, 3), "uint8", "frame", "32x32 object crops"),
      "obj_mask": f((F, V, S), "bool", "frame", "slot holds a visible object"),
      "obj_index": f((F, V, S), "int8", "frame", "object slot shown in each view slot, -1 pad"),
      # actions (steps 0..num_steps-1), continuous as sent to the env and discretised (§7.2)
      "pose0_position": f((T, 2), "float32", "step", "pick / push start (x, y) in metres"),
      "pose0_rotation": f((T, 4), "float32", "step", "quaternion (x, y, z, w)"),
      "pose1_position": f((T, 2), "float32", "step", "place / push end (x, y)"),
      "pose1_rotation": f((T, 4), "float32", "step", "quaternion (x, y, z, w)"),
      "action_bins": f((T, 12), "int16", "step", "bin per head, ACTION_BINS order"),
      "step_success": f((T,), "bool", "step", "success flag after each action"),
      "step_failure": f((T,), "bool", "step", "failure flag after each action"),
      # object metadata per layout slot (seg id of slot i = layout.SEG_FIRST_OBJECT + i)
      "n_objects": f((), "int8", "static", "active object slots"),
      "obj_type": f((S,), "int16", "static", "vimajax.assets encyclopedia object index"),
      "obj_texture": f((S,), "int16", "static", "encyclopedia texture index"),
      "obj_size": f((S, 3), "float32", "static", "full extents (m)"),
      "obj_fixed": f((S,), "bool", "static", "static base object"),
      "obj_active": f((S,), "bool", "static", "slot in use"),
  }
  if not cfg.store_rgb:
    del specs["rgb"]
  return specs


# Fields an episode source must return (batched, leading axis B), besides `prompt` (list of str).
SOURCE_FIELDS = (
    "success", "num_steps", "asset_name", "asset_type", "asset_rgb", "asset_seg", "asset_obj_ids",
    "rgb", "seg", "ee", *ACTION_KEYS, "step_success", "step_failure",
    "obj_type", "obj_texture", "obj_size", "obj_fixed", "obj_active",
)


def placeholder_id(name: str) -> int:
  try:
    return PLACEHOLDER_NAMES.index(name)
  except ValueError:
    raise SchemaError(f"unknown placeholder {name!r}; valid: {', '.join(PLACEHOLDER_NAMES)}") from None


def task_id(name: str) -> int:
  if name not in TASK_NAMES:
    raise SchemaError(f"unknown task {name!r}; valid: {', '.join(TASK_NAMES)}")
  return TASK_NAMES.index(name)


def discretize_actions(actions: dict[str, np.ndarray]) -> np.ndarray:
  """Continuous actions -> int16 bins [..., 12] (policy spec §7.2; local until models/action.py).

  u_pos = (p - low) / (high - low), u_rot = (q + 1) / 2, clipped to [0, 1]; bin = index of the
  first boundary of linspace(0, 1, n) that is >= u (torch.bucketize, right=False).
  """
  us = []
  for key in ACTION_KEYS:
    a = np.asarray(actions[key], np.float32)
    if "position" in key:
      u = (a - POSITION_LOW) / (POSITION_HIGH - POSITION_LOW)
    else:
      u = (a + np.float32(1)) / np.float32(2)
    us.append(np.clip(u, 0, 1))
  u = np.concatenate(us, axis=-1)
  out = np.empty(u.shape, np.int16)
  for j, n in enumerate(ACTION_BINS):
    out[..., j] = np.searchsorted(np.linspace(0, 1, n, dtype=np.float32), u[..., j], side="left")
  return out


def undiscretize_bins(bins: np.ndarray) -> dict[str, np.ndarray]:
  """Bins [..., 12] -> continuous actions by the released decoding u = k / n (§7.2), clipped."""
  u = np.asarray(bins, np.float32) / np.asarray(ACTION_BINS, np.float32)
  out, j = {}, 0
  for key in ACTION_KEYS:
    d = ACTION_DIMS[key]
    v = u[..., j:j + d]
    if "position" in key:
      out[key] = np.clip(v * (POSITION_HIGH - POSITION_LOW) + POSITION_LOW, POSITION_LOW, POSITION_HIGH)
    else:
      out[key] = np.clip(2 * v - 1, -1, 1)
    j += d
  return out


@dataclasses.dataclass(frozen=True)
class EpisodeRequest:
  """One attempt to generate: episodes are a pure function of these four values."""
  task: str
  partition: str
  attempt: int
  seed: int

  def key_ints(self) -> tuple[int, int, int, int]:
    """(seed, task_id, partition_id, attempt): what a source derives its randomness from."""
    return (self.seed, task_id(self.task), PARTITIONS.index(self.partition), self.attempt)

  @property
  def level(self) -> str:
    """The vimajax.tasks level name of the partition ('train', 'L1'..'L4'), for episode_key."""
    return PARTITION_LEVELS[self.partition]


class EpisodeSource:
  """Interface of an episode source (the simulator rollout, or the synthetic test source).

  `generate(requests)` runs len(requests) <= capacity episodes (num_envs unless the source queues
  several episodes per env slot) and returns a dict with every name in
  SOURCE_FIELDS as a numpy array with leading axis B = len(requests) and the per-episode shape of
  `field_specs(cfg)` (padded; 'rgb' is required even when store_rgb is off, since crops are cut from
  it), plus 'prompt': a list of B strings. A source may also return the object-centric fields
  (obj_bbox/obj_crop/obj_mask/obj_index and/or the four asset_* ones) computed on the device by the
  rule of vimajax.data.objects; the writer then takes them as they are, and 'rgb' may be left out
  when store_rgb is off. Failed episodes are returned too (success False): the
  driver counts and discards them. The output must depend only on the requests.
  """
  name: str = "abstract"
  synthetic: bool = False

  def __init__(self, cfg: DataConfig, num_envs: int, backend: str = "auto"):
    self.cfg, self.num_envs, self.backend = cfg, num_envs, backend
    self.capacity = num_envs

  def generate(self, requests: "list[EpisodeRequest]") -> dict:
    raise NotImplementedError
