"""Core types and shared rules of the VIMA-Bench tasks (spec §6), written for ONE env.

Every task produces the same pytree types, so a batch may mix tasks and one compiled rollout serves
it (dispatch on `Episode.task_id` with `lax.switch`):

* `Episode`  what `sample` draws: the `Layout`, the goals as fixed slots (`Goals`, `MAX_GOALS`), the
  distractor mask, task parameters as integers/floats, the prompt (`PromptSpec`) and an `ok` flag.
* `TaskState` what `evaluate` carries between steps: remaining goals, removal counter, step count
  and a few latched flags.
* `Action`   the VIMA action (positions xy, quaternions xyzw), consumed by the primitives.

Positions. Physics reports each object's frame at its bounding-box centre (vimajax/layout.py).
VIMA measures every success radius from its URDF origin, which `ObjectType.origin` locates in that
frame (bowl and pan are off-centre). `ref_xy` turns frame poses into VIMA reference points; goal
targets are stored as reference points. The centre-of-mass offset of bowl/frame in PyBullet (§1.8)
is not reproduced: only fixed base objects have it and they never move.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vimajax.assets import encyclopedia as enc
from vimajax.assets import shapes as _shapes
from vimajax.layout import Layout, MAX_OBJECTS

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


# ---------------------------------------------------------------------------------------------
# Per-type tables (numpy constants; indexing them with a traced type id is a gather).

def _table(fn, dtype=np.float32) -> np.ndarray:
  return np.asarray([fn(o) for o in enc.OBJECTS], dtype)


EXTENT = _table(lambda o: o.extent)  # [T, 3] geometry extents at scaling 1
SIZE_LOW = _table(lambda o: o.size_low)  # [T, 3] §3.1 sampling range
SIZE_HIGH = _table(lambda o: o.size_high)
SYMMETRY = _table(lambda o: o.symmetry)  # [T]
PROFILE = _table(lambda o: o.profile, np.int32)  # [T]
MOVABLE = _table(lambda o: o.movable, bool)  # [T]
ORIGIN = _table(lambda o: o.origin)  # [T, 3] VIMA URDF origin in the bbox-centre frame
FOLLOWS_SAMPLE = _table(lambda o: o.size_follows_sample, bool)  # [T]
CONTAINER_RULE = _table(lambda o: o.kind == "container", bool)  # [T] height / 1.1
HOLLOW = _table(lambda o: o.name in ("frame", "square"), bool)  # [T] outline objects (§7.0)


def _variants():
  dark = np.arange(len(enc.TEXTURES), dtype=np.int32)
  light = dark.copy()
  for i, n in enumerate(enc.TEXTURE_NAMES):
    try:
      dark[i] = enc.texture_index(enc.dark_variant(n))
      light[i] = enc.texture_index(enc.light_variant(n))
    except ValueError:
      pass  # no pair (single textures, paisleys, olive, gray): its own variant
  return dark, light


DARK_OF, LIGHT_OF = _variants()  # [X] texture -> its dark / light variant

# Top-down footprints, rows (pos xyz, quat wxyz, half-size xyz) at scaling 1; half-size 0 = unused.
# The "hull" collision boxes of vimajax.assets.shapes (what the physics collides with, so every
# pick point grips), except the outline objects frame and square, whose visible bars ("parts")
# are what VIMA's rendered occupancy mask shows (their inside stays free, as in §1.7).
def _footprint_table() -> np.ndarray:
  t = _shapes.box_table("hull")
  parts = _shapes.box_table("parts")
  for i, o in enumerate(enc.OBJECTS):
    if o.kind in ("frame", "square"):
      t[i] = parts[i]
  return t


BOXES = _footprint_table()  # [T, MAX_BOXES, 10]
HULL_BOXES = _shapes.box_table("hull")  # [T, MAX_BOXES, 10] what the physics collides with


def collision_radius(obj_type, size) -> jnp.ndarray:
  """Largest xy distance of a hull-box corner from the bbox centre of an object of extents `size`."""
  b = jnp.asarray(HULL_BOXES)[obj_type]
  ext = jnp.asarray(EXTENT)[obj_type]
  scale = jnp.where(ext > 0, size / jnp.where(ext > 0, ext, 1.0), 1.0)[:2]
  c, h, yaw = b[:, :2] * scale, b[:, 7:9] * scale, yaw_of_quat(b[:, 3:7])
  signs = jnp.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])
  corners = c[:, None, :] + rot2(yaw[:, None], signs[None] * h[:, None, :])  # [B, 4, 2]
  r = jnp.linalg.norm(corners, axis=-1) * jnp.all(h > 0, -1)[:, None]
  return jnp.max(r)


class Stream:
  """All the randomness of one sampling call, cut from ONE threefry draw of `n` uniforms.

  Shapes and offsets are static, so this is trace-time bookkeeping; a single draw compiles about
  ten times faster than one `jax.random` call per choice (CPU: 40 calls ~7 s, one call ~0.7 s).
  """

  def __init__(self, key, n: int = 4096):
    self.u = jax.random.uniform(key, (n,), jnp.float32, 1e-7, 1.0 - 1e-7)
    self.n, self.i = n, 0

  def uniform(self, shape=(), lo=0.0, hi=1.0) -> jnp.ndarray:
    size = int(np.prod(shape))
    if self.i + size > self.n:
      raise TaskError(f"random stream exhausted ({self.n} values); pass a larger n to Stream")
    x = self.u[self.i:self.i + size].reshape(shape)
    self.i += size
    return lo + (hi - lo) * x

  def randint(self, shape, lo, hi) -> jnp.ndarray:
    """Uniform integers in [lo, hi) (lo, hi may be traced)."""
    lo, hi = jnp.asarray(lo, jnp.int32), jnp.asarray(hi, jnp.int32)
    x = lo + jnp.floor(self.uniform(shape) * (hi - lo).astype(jnp.float32)).astype(jnp.int32)
    return jnp.clip(x, lo, jnp.maximum(hi - 1, lo))

  def gumbel(self, shape) -> jnp.ndarray:
    return -jnp.log(-jnp.log(self.uniform(shape)))

  def bernoulli(self, p) -> jnp.ndarray:
    return self.uniform() < p


def as_stream(rs, n: int = 512) -> Stream:
  """`rs` itself if it is a Stream, else a fresh Stream from the key `rs` (one threefry draw)."""
  return rs if isinstance(rs, Stream) else Stream(rs, n)


def sample_size(rs, obj_type) -> jnp.ndarray:
  """Uniform per-axis draw from the §3.1 range of `obj_type` (int []): float [3].

  `rs` is a Stream (preferred: compiles fast) or a PRNG key."""
  rs = as_stream(rs, 3)
  lo, hi = jnp.asarray(SIZE_LOW)[obj_type], jnp.asarray(SIZE_HIGH)[obj_type]
  return lo + (hi - lo) * rs.uniform((3,))


def geometry_size(obj_type, sampled, scaling=1.0) -> jnp.ndarray:
  """jnp twin of `encyclopedia.geometry_size`: the extents a `Layout.size` holds, float [3]."""
  sampled = jnp.asarray(sampled, jnp.float32)
  z_div = jnp.where(jnp.asarray(CONTAINER_RULE)[obj_type], 1.1, 1.0)
  templ = sampled.at[2].set(sampled[2] / z_div)
  base = jnp.where(jnp.asarray(FOLLOWS_SAMPLE)[obj_type], templ, jnp.asarray(EXTENT)[obj_type])
  return base * jnp.broadcast_to(jnp.asarray(scaling, jnp.float32), (3,))


# ---------------------------------------------------------------------------------------------
# Rotations.

def yaw_of_quat(q) -> jnp.ndarray:
  """Yaw (about +z) of MuJoCo quaternions (w, x, y, z), [..., 4] -> [...]."""
  w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_of_yaw(yaw) -> jnp.ndarray:
  """MuJoCo quaternion (w, x, y, z) of a pure yaw, [...] -> [..., 4]."""
  h = 0.5 * jnp.asarray(yaw, jnp.float32)
  z = jnp.zeros_like(h)
  return jnp.stack([jnp.cos(h), z, z, jnp.sin(h)], -1)


def rot2(yaw, v) -> jnp.ndarray:
  """Rotate 2-D vectors v [..., 2] by yaw [...]."""
  c, s = jnp.cos(yaw), jnp.sin(yaw)
  return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def ref_xy(obj_type, pos, yaw) -> jnp.ndarray:
  """VIMA reference point (URDF origin) xy: type [...], pos [..., 3], yaw [...] -> [..., 2]."""
  return pos[..., :2] + rot2(yaw, jnp.asarray(ORIGIN)[obj_type][..., :2])


def yaw_close(yaw0, yaw1, symmetry) -> jnp.ndarray:
  """§6.1 rotation match: |Δ| mod symmetry, folded, < 15°; symmetry 0 ignores rotation."""
  sym = jnp.where(symmetry > 0, symmetry, 1.0)
  d = jnp.mod(jnp.abs(yaw0 - yaw1), sym)
  d = jnp.minimum(d, sym - d)
  return (symmetry <= 0) | (d < ROT_EPS)


def footprint_boxes(obj_type, size):
  """The footprint of one object scaled to `size` [3]: centres [B, 2], half sizes [B, 2], yaws [B]
  in the object frame (unused rows have half size 0)."""
  b = jnp.asarray(BOXES)[obj_type]
  ext = jnp.asarray(EXTENT)[obj_type]
  scale = jnp.where(ext > 0, size / jnp.where(ext > 0, ext, 1.0), 1.0)
  return b[:, :2] * scale[:2], b[:, 7:9] * scale[:2], yaw_of_quat(b[:, 3:7])


def footprint_contains(obj_type, size, pos, yaw, xy) -> jnp.ndarray:
  """Whether points xy [..., 2] lie in the top-down footprint of an object at (pos [3], yaw)."""
  c, h, by = footprint_boxes(obj_type, size)
  centre = pos[:2] + rot2(yaw, c)  # [B, 2]
  d = xy[..., None, :] - centre  # [..., B, 2]
  local = rot2(-(yaw + by), d)
  inside = jnp.all(jnp.abs(local) <= h, -1) & jnp.all(h > 0, -1)
  return jnp.any(inside, -1)


def footprint_point(key, obj_type, size, pos, yaw) -> jnp.ndarray:
  """A uniform random point [2] of an object's footprint (box chosen by area, then uniform)."""
  c, h, by = footprint_boxes(obj_type, size)
  area = 4.0 * h[:, 0] * h[:, 1]
  u = jax.random.uniform(key, (3,))
  cdf = jnp.cumsum(area) / jnp.maximum(jnp.sum(area), 1e-12)
  i = jnp.minimum(jnp.sum(cdf < u[0]), area.shape[0] - 1)
  uv = (2.0 * u[1:] - 1.0) * h[i]
  local = c[i] + rot2(by[i], uv)
  return jnp.where(jnp.sum(area) > 0, pos[:2] + rot2(yaw, local), pos[:2])


# ---------------------------------------------------------------------------------------------
# Core types.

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


def initial_object_pose(layout: Layout) -> tuple[jnp.ndarray, jnp.ndarray]:
  """The reset pose of every slot: pos [S, 3], quat [S, 4] (w, x, y, z)."""
  return layout.pos, quat_of_yaw(layout.yaw)


# ---------------------------------------------------------------------------------------------
# Shared rules (§6.1-6.4). `obj_pos` [S, 3], `obj_quat` [S, 4] (w, x, y, z) are the physics poses.

def object_ref(episode: Episode, obj_pos, obj_quat) -> tuple[jnp.ndarray, jnp.ndarray]:
  """Reference xy [S, 2] and yaw [S] of every slot."""
  yaw = yaw_of_quat(obj_quat)
  return ref_xy(episode.layout.obj_type, obj_pos, yaw), yaw


def goal_matches(episode: Episode, ref, yaw) -> jnp.ndarray:
  """Pose match of each goal's object with its target (§6.1), bool [G]; strict `<` pos_eps."""
  g = episode.goals
  d = jnp.linalg.norm(ref[g.obj] - g.pos[:, :2], axis=-1)
  return (d < episode.pos_eps) & yaw_close(yaw[g.obj], g.yaw, g.symmetry)


def testable(state: TaskState, goals: Goals, include_oracle_goals) -> jnp.ndarray:
  """Goals the update may test: pending, and not oracle-only unless in data-generation mode."""
  return state.remaining & (jnp.asarray(include_oracle_goals) | ~goals.oracle_only)


def update_policy_f(state: TaskState, goals: Goals, matched, tested) -> TaskState:
  """Policy F (§6.2): only the first tested goal may be removed this step."""
  first = jnp.argmax(tested)
  hit = jnp.any(tested) & matched[first]
  remove = hit & (jnp.arange(tested.shape[0]) == first)
  return _remove(state, remove)


def update_policy_a(state: TaskState, goals: Goals, matched, tested) -> TaskState:
  """Policy A (§6.2): every tested goal that matches is removed this step."""
  return _remove(state, tested & matched)


def _remove(state: TaskState, remove) -> TaskState:
  return state.replace(remaining=state.remaining & ~remove,
                       n_removed=state.n_removed + jnp.sum(remove).astype(jnp.int32))


def distractor_violation(episode: Episode, ref, yaw) -> jnp.ndarray:
  """§6.3 over every non-oracle goal ever created, bool []."""
  g, eps = episode.goals, episode.pos_eps
  goal_ok = g.valid & ~g.oracle_only  # [G]
  dis = episode.distractor & episode.layout.active  # [S]
  # Rule 1: a distractor at a goal's target (position only).
  d1 = jnp.linalg.norm(ref[None, :, :] - g.pos[:, None, :2], axis=-1)  # [G, S]
  rule1 = d1 < eps
  # Rule 2: a goal's object on a distractor's pose, with the object's own symmetry.
  d2 = jnp.linalg.norm(ref[g.obj][:, None, :] - ref[None, :, :], axis=-1)  # [G, S]
  rule2 = (d2 < eps) & yaw_close(yaw[g.obj][:, None], yaw[None, :], g.symmetry[:, None])
  return jnp.any((rule1 | rule2) & goal_ok[:, None] & dis[None, :])


def outside_workspace(xy) -> jnp.ndarray:
  """xy [..., 2] outside the inclusive box [0.25, 0.75] x [-0.5, 0.5]."""
  lo, hi = jnp.asarray(WORKSPACE_LOW), jnp.asarray(WORKSPACE_HIGH)
  return jnp.any((xy < lo) | (xy > hi), axis=-1)


def pending_out_of_workspace(episode: Episode, pending, ref, first_only: bool) -> jnp.ndarray:
  """§6.4: an object of the pending goals (or only the first one) outside the workspace, bool []."""
  out = outside_workspace(ref[episode.goals.obj]) & pending  # [G]
  if first_only:
    return jnp.any(pending) & out[jnp.argmax(pending)]
  return jnp.any(out)


def evaluate_generic(episode: Episode, state: TaskState, obj_pos, obj_quat, include_oracle_goals,
                     *, policy: str, first_only_workspace: bool, distractor_when_done: bool,
                     tested=None):
  """The common success/failure rule of the suction tasks (§6.2-6.4, §7.0).

  policy "F" or "A"; `first_only_workspace` for tasks 01/06/07/08; `distractor_when_done` for
  tasks 04/05 (the distractor check runs only once the required goals are done, else every step).
  `tested` optionally narrows the goals the update may test (task 05 hides its restore phase).
  Returns (state, success [], failure []).
  """
  if policy not in ("F", "A"):
    raise TaskError(f"unknown goal policy {policy!r}; valid: F, A")
  g = episode.goals
  ref, yaw = object_ref(episode, obj_pos, obj_quat)
  matched = goal_matches(episode, ref, yaw)
  t = testable(state, g, include_oracle_goals)
  if tested is not None:
    t = t & tested
  update = update_policy_f if policy == "F" else update_policy_a
  state = update(state, g, matched, t)
  state = state.replace(num_steps=state.num_steps + 1)
  required = state.remaining & ~g.oracle_only
  done = ~jnp.any(required)
  violation = distractor_violation(episode, ref, yaw)
  if distractor_when_done:
    failure = done & violation
  else:
    failure = violation
  success = done & ~failure
  out = pending_out_of_workspace(episode, required, ref, first_only_workspace)
  failure = failure | (~success & out)
  return state, success, failure


def place_action(pick_xy, obj_ref_xy, obj_yaw, target_xy, target_yaw) -> Action:
  """§6.5 steps 5-7: pick with identity rotation; place rotation R_target·R_z(-ψ) so the
  object's reference point lands on the target with the target yaw. Clipped."""
  a = target_yaw - obj_yaw
  place = target_xy + rot2(a, pick_xy - obj_ref_xy)
  h = 0.5 * a
  ident = jnp.array([0.0, 0.0, 0.0, 1.0], jnp.float32)
  q1 = jnp.stack([0.0 * h, 0.0 * h, jnp.sin(h), jnp.cos(h)]).astype(jnp.float32)
  return clip_action(Action(pick_xy.astype(jnp.float32), ident, place.astype(jnp.float32), q1))


def oracle_generic(key, episode: Episode, state: TaskState, obj_pos, obj_quat) -> Action:
  """Generic oracle (§6.5) on the first pending goal, oracle-only goals included.

  With one object per goal, steps 2-3 reduce to that object. Occlusion in the top-down mask is not
  modelled (the object is always taken as visible). If no goal is pending the action is computed
  for the last goal; callers stop stepping once the episode is done.
  """
  g = episode.goals
  i = jnp.argmax(state.remaining)
  i = jnp.where(jnp.any(state.remaining), i, jnp.argmax(jnp.cumsum(g.valid)))
  slot = g.obj[i]
  lay = episode.layout
  ref, yaw = object_ref(episode, obj_pos, obj_quat)
  pick = footprint_point(key, lay.obj_type[slot], lay.size[slot], obj_pos[slot], yaw[slot])
  return place_action(pick, ref[slot], yaw[slot], g.pos[i, :2], g.yaw[i])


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
  """OBJECTS indices of a tuple of prompt names (errors list the valid names)."""
  return np.asarray([enc.object_index(n) for n in names], np.int32)


def tex_ids(names) -> np.ndarray:
  """TEXTURES indices of a tuple of texture names (errors list the valid names)."""
  return np.asarray([enc.texture_index(n) for n in names], np.int32)
