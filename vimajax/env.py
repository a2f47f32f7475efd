"""A VIMA-Bench-compatible API (vima-bench §8-§9): `make(task)` returns a Gym-style env whose
`reset`, `prompt`, `prompt_assets`, `step(action_dict)`, `meta_info`, `action_space` and
`task.oracle_max_steps` follow VIMA-Bench, so agents written against it run unchanged;
`make_batch(tasks, num_envs)` gives the same dicts with a leading batch axis.

Under the hood everything is a batch: the task functions (`vimajax.tasks`, dispatched by a
`vimajax.rollout.TaskSet`) and the executor are pure functions on ONE env, batched by the single
`jax.vmap` of `_Programs` and compiled once per (tasks, configs, executor); a single env is a
batch of one. Observations and prompt images are drawn on the host with
`vimajax.render.CpuRenderer` (every backend; the GPU batch renderer is not wired in yet) and
relabelled to VIMA's segmentation ids (plane 0, table 1, objects from 5 with suction / 4 with the
spatula in slot order, 255 empty; prompt object image: object 0; prompt scene: objects 2, 3, ...).

Executors: "physics" (`vimajax.primitives` pick-place / push in the MJX world; a failed primitive
ends the episode with done=True, like VIMA's motion timeout) or "kinematic", an IDEALISED executor
(`vimajax.tasks.kinematic`: the picked object teleports rigidly; no physics) for fast CPU tests.
"auto" picks physics. Seeds: the n-th reset after `seed(s)` samples from
fold_in(fold_in(fold_in(PRNGKey(s), task_id), env_index), n); `reset(key=...)` samples a given key
(e.g. `vimajax.tasks.episode_key(task, level, i)`, the key of dataset / evaluation episodes).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from vimajax import layout as L
from vimajax.assets import encyclopedia as enc
from vimajax.tasks import ALL_TASKS, PARTITIONS, base, prompts as pr
from vimajax.tasks.partitions import LEVEL_FILES

VIEWS = ("front", "top")
MODALITIES = ("rgb", "segm")
BACKENDS = ("auto", "jax", "warp")
EXECUTORS = ("auto", "physics", "kinematic")
ACTION_KEYS = ("pose0_position", "pose0_rotation", "pose1_position", "pose1_rotation")
POS_LOW, POS_HIGH = np.float32(base.WORKSPACE_LOW), np.float32(base.WORKSPACE_HIGH)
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


# ------------------------------------------------------------------------------ spaces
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


# ------------------------------------------------------------------------------ compiled programs
def _configs(names, task_kwargs):
  from vimajax.tasks import get_task
  uniq = tuple(dict.fromkeys(names))
  if task_kwargs and set(task_kwargs) <= set(ALL_TASKS) | set(REGISTRY_KEYS):
    per = {resolve_task(k): v for k, v in task_kwargs.items()}
  else:
    per = {n: task_kwargs for n in uniq}
  cfgs = {}
  for n in uniq:
    cfg = get_task(n).default_config()
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in (per.get(n) or {}).items()}
    fields = {f.name for f in dataclasses.fields(cfg)}
    if set(kw) - fields:
      raise EnvError(f"task_kwargs {sorted(set(kw) - fields)} unknown for {n}; valid: "
                     f"{', '.join(sorted(fields))}")
    cfgs[n] = dataclasses.replace(cfg, **kw)
  return uniq, tuple(cfgs[n] for n in uniq)


@functools.lru_cache(maxsize=8)
def _programs(names: tuple, cfgs: tuple, executor: str, backend: str,
              num_envs: int) -> "_Programs":
  return _Programs(names, cfgs, executor, backend, num_envs)


class _Programs:
  """The jitted batched reset / step / oracle of one task set, shared by every env made for it."""

  def __init__(self, names, cfgs, executor, backend, num_envs):
    from vimajax import rollout as ro
    from vimajax.world import World, WorldConfig
    self.taskset = ro.TaskSet(names, None, configs=dict(zip(names, cfgs)))
    # warp sizes its contact buffers for a number of worlds; jax needs no such hint
    self.world = World(WorldConfig(impl="jax") if backend != "warp" else
                       WorldConfig(impl="warp", num_envs=num_envs))
    self.executor = executor
    self._renderer = None
    ts, w = self.taskset, self.world

    def poses(es):
      return w.object_poses(es) if executor == "physics" else es

    def qpos(ep, es):
      if executor == "physics":
        return es.data.qpos
      lay, (pos, quat) = ep.layout, es
      slots = jnp.where(lay.active[:, None], jnp.concatenate([pos, quat], -1),
                        w.slot_hold_pose(lay))
      return w.reset_qpos(lay).at[jnp.asarray(w.ix.slot_qpos)].set(slots)

    def reset(key, task_id, include):
      ep = ts.sample(key, task_id)
      es = w.reset(ep.layout) if executor == "physics" else base.initial_object_pose(ep.layout)
      st = ts.init_state(ep)
      st, _, _ = ts.evaluate(ep, st, *poses(es), include)  # §9.3 the action-less step
      return ep, es, st, qpos(ep, es)

    def execute(es, ep, a, st):
      check = lambda s, p, q: ts.constraint_check(ep, s, p, q)
      if executor == "kinematic":
        es2, st2 = ro.KinematicExecutor().execute(es, ep, a, st, check)
        return es2, st2, jnp.asarray(False)
      from vimajax import primitives as prim
      ad = dict(pose0_position=a.pose0_position, pose0_rotation=a.pose0_rotation,
                pose1_position=a.pose1_position, pose1_rotation=a.pose1_rotation)
      es2, info = jax.lax.cond(ep.layout.ee == L.SPATULA, lambda s: prim.push(w, s, ad),
                               lambda s: prim.pick_place(w, s, ad), es)
      return es2, check(st, *w.object_poses(es2)), info.failed

    def step(es, ep, st, a, moved, include):
      es2, st2, timeout = execute(es, ep, a, st)
      es2 = jax.tree.map(lambda x, y: jnp.where(moved, x, y), es2, es)
      st2 = jax.tree.map(lambda x, y: jnp.where(moved, x, y), st2, st)
      st3, s, f = ts.evaluate(ep, st2, *poses(es2), include)
      st3 = jax.tree.map(lambda x, y: jnp.where(timeout, x, y), st2, st3)  # timeout: no update
      return es2, st3, s, f, timeout & moved, qpos(ep, es2)

    def oracle(key, ep, st, es):
      return ts.oracle(key, ep, st, *poses(es))

    self._fns = dict(reset=reset, step=step)
    self._jit = {}
    self.oracle = jax.jit(jax.vmap(oracle))

  def fn(self, name: str, include_oracle_goals: bool):
    """jit(vmap(reset | step)) with `include_oracle_goals` static (compiled on first use)."""
    k = (name, bool(include_oracle_goals))
    if k not in self._jit:
      f = functools.partial(self._fns[name], include=bool(include_oracle_goals))
      self._jit[k] = jax.jit(jax.vmap(f))
    return self._jit[k]

  @property
  def renderer(self):
    if self._renderer is None:
      import atexit
      from vimajax.render import CpuRenderer
      self._renderer = CpuRenderer(self.world)
      atexit.register(self._renderer.close)  # before EGL itself is torn down at exit
    return self._renderer


def _physics_available() -> bool:
  try:
    from vimajax import primitives as prim
  except ImportError:
    return False
  return hasattr(prim, "pick_place") and hasattr(prim, "push")


def _resolve_options(modalities, backend, executor):
  mods = tuple(modalities)
  if not mods or any(m not in MODALITIES for m in mods) or len(set(mods)) != len(mods):
    raise EnvError(f"modalities {mods} invalid: a non-empty subset of {MODALITIES} ('depth' is "
                   f"not supported, as in VIMA-Bench)")
  if backend not in BACKENDS:
    raise EnvError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
  if executor not in EXECUTORS:
    raise EnvError(f"unknown executor {executor!r}; valid: {', '.join(EXECUTORS)}")
  if backend == "auto":
    backend = "warp" if jax.default_backend() == "gpu" else "jax"
  if executor == "auto":
    executor = "physics" if _physics_available() else "kinematic"
  return mods, backend, executor


def _seg_lut(active, first: int) -> np.ndarray:
  """uint8 [256] vimajax segmentation id -> VIMA id (slot i -> first + rank among active)."""
  lut = np.arange(256, dtype=np.uint8)
  rank = np.cumsum(active) - 1
  for s in range(active.shape[0]):
    lut[L.SEG_FIRST_OBJECT + s] = first + rank[s] if active[s] else L.SEG_EMPTY
  return lut


def _obj_entry(obj_id, t, x, with_info: bool = False):
  o, tex = enc.OBJECTS[int(t)], enc.TEXTURES[int(x)]
  if not with_info:
    return {"obj_id": int(obj_id), "obj_name": o.name, "obj_color": tex.name}
  return {"obj_name": o.name, "obj_assets": None, "obj_size_range": {"low": o.size_low,
          "high": o.size_high}, "obj_from_template": o.size_follows_sample,
          "obj_replace_fn": None, "obj_pose_transform_fn": None, "obj_alias": list(o.aliases),
          "obj_novel_name": list(o.novel_names), "obj_template_file": None,
          "obj_symmetry": o.symmetry, "obj_profile": o.profile, "texture_name": tex.name,
          "texture_color_value": tex.rgb, "texture_texture_asset": None,
          "texture_alias": None, "texture_novel_name": None}


class BatchEnv:
  """`num_envs` VIMA envs stepped together: every dict of `Env` with a leading batch axis
  (obs arrays [B, ...], `ee` int [B], reward float32 [B], done / success / failure bool [B]);
  `prompt`, `prompt_assets` and `meta_info` are lists of B per-env values. Envs of a mixed-task
  batch share one compiled program (`lax.switch` on the task id)."""

  def __init__(self, task_names, modalities=MODALITIES, task_kwargs=None, seed=None,
               backend="auto", executor="auto"):
    self.modalities, self.backend, self.executor = _resolve_options(modalities, backend, executor)
    self.task_names = tuple(resolve_task(n) for n in task_names)
    if not self.task_names:
      raise EnvError("a batch needs at least one env")
    self.num_envs = len(self.task_names)
    uniq, cfgs = _configs(self.task_names, task_kwargs)
    self._cfg = dict(zip(uniq, cfgs))
    self._p = _programs(uniq, cfgs, self.executor, self.backend,
                        self.num_envs if self.backend == "warp" else 1)
    self._tids = jnp.asarray([ALL_TASKS.index(n) for n in self.task_names], jnp.int32)
    self._ep = None
    self.seed(seed)

  # ------------------------------------------------------------------------ seeding
  def seed(self, seed=None):
    """VIMA `env.seed`: restart the episode stream (None -> 0, so runs are reproducible)."""
    self._seed, self._n_reset = 0 if seed is None else int(seed), 0
    return [self._seed]

  @property
  def global_seed(self):
    return (self._seed, self._seed)

  def _stream_keys(self):
    k0 = jax.random.PRNGKey(self._seed)
    keys = [jax.random.fold_in(jax.random.fold_in(jax.random.fold_in(k0, int(t)), i),
                               self._n_reset) for i, t in enumerate(np.asarray(self._tids))]
    self._n_reset += 1
    return jnp.stack(keys)

  # ------------------------------------------------------------------------ reset / step
  def reset(self, key=None, include_oracle_goals: bool = False):
    """Sample, build prompts and meta info, run the action-less step; -> obs. `key`: raw keys
    uint32 [B, 2] (or typed [B]) to sample instead of the seed stream."""
    keys = self._stream_keys() if key is None else jnp.asarray(key)
    if jnp.issubdtype(keys.dtype, jax.dtypes.prng_key):
      keys = jax.random.key_data(keys)
    if keys.shape != (self.num_envs, 2):
      raise EnvError(f"reset key must be raw uint32 [{self.num_envs}, 2], got {keys.shape}")
    ep, es, st, qpos = self._p.fn("reset", include_oracle_goals)(keys, self._tids)
    ok = np.asarray(ep.ok)
    if not ok.all():
      bad = [f"env {i} ({self.task_names[i]})" for i in np.flatnonzero(~ok)]
      raise SamplingError(f"sampling failed for {', '.join(bad)} with seed {self._seed}: call "
                          f"reset() again (the stream moves on) or pick another seed")
    self._keys, self._ep, self._es, self._st, self._qpos = keys, ep, es, st, qpos
    self._n_step = 0
    self._host = pr.to_host(ep)
    self._ep_i = [jax.tree.map(lambda x: x[i], self._host) for i in range(self.num_envs)]
    self.prompt, self.prompt_assets, self.meta_info, self._lut = [], [], [], []
    from vimajax.tasks import get_task
    for i, e in enumerate(self._ep_i):
      lay = e.layout
      first = 4 if int(lay.ee) == L.SPATULA else 5
      self._lut.append(_seg_lut(np.asarray(lay.active), first))
      self.prompt.append(get_task(self.task_names[i]).prompt(e))
      self.prompt_assets.append(self._assets(e))
      act = np.flatnonzero(lay.active)
      self.meta_info.append({
          "end_effector_type": "spatula" if int(lay.ee) == L.SPATULA else "suction",
          "n_objects": int(act.size), "difficulty": "easy", "views": list(VIEWS),
          "modalities": list(self.modalities), "seed": self._seed,
          "action_bounds": {"low": POS_LOW.copy(), "high": POS_HIGH.copy()},
          "robot_components": [2, 3] if int(lay.ee) == L.SPATULA else [2, 3, 4],
          "obj_id_to_info": {first + r: _obj_entry(0, lay.obj_type[s], lay.texture[s], True)
                             for r, s in enumerate(act)}})
    return self._obs()

  def step(self, action=None, skip_oracle: bool = True):
    """`action`: dict of float32 [B, 2] / [B, 4] (validated, §9.4) or None (no motion).
    -> (obs, reward float32 [B] (always 0), done bool [B],
        info {"prompt", "success", "failure"})."""
    if self._ep is None:
      raise EnvError("call reset() before step()")
    b = self.num_envs
    if action is None:
      ident = np.tile(np.float32([0, 0, 0, 1]), (b, 1))
      a = {k: (np.tile(POS_LOW, (b, 1)) if k.endswith("position") else ident) for k in ACTION_KEYS}
      moved = jnp.zeros((b,), bool)
    else:
      a, moved = validate_action(action, batch=b), jnp.ones((b,), bool)
    act = base.Action(**{k: jnp.asarray(v) for k, v in a.items()})
    es, st, s, f, timeout, qpos = self._p.fn("step", not skip_oracle)(
        self._es, self._ep, self._st, act, moved)
    self._es, self._st, self._qpos = es, st, qpos
    self._n_step += 1
    s, f, t = np.asarray(s), np.asarray(f), np.asarray(timeout)
    info = {"prompt": list(self.prompt), "success": s, "failure": f}
    return self._obs(), np.zeros((b,), np.float32), s | f | t, info

  def oracle_action(self) -> dict:
    """The tasks' oracle (§6.5, privileged state) for the current state: dict of float32 [B, ...]
    already clipped to the bounds."""
    keys = jax.vmap(lambda k: jax.random.fold_in(k, 1_000_003 + self._n_step))(self._keys)
    a = base.clip_action(self._p.oracle(keys, self._ep, self._st, self._es))
    return {k: np.asarray(getattr(a, k), np.float32) for k in ACTION_KEYS}

  @property
  def oracle_max_steps(self) -> list[int]:
    """Per env: cfg.oracle_max_steps, or the value VIMA reports before the first reset."""
    out = []
    for n in self.task_names:
      cfg = self._cfg[n]
      pre = getattr(cfg, "oracle_max_steps_at_construction", None)
      out.append(int(pre if (self._ep is None and pre is not None) else cfg.oracle_max_steps))
    return out

  @property
  def obj_ids(self) -> list[dict]:
    out = []
    for i, e in enumerate(self._ep_i):
      act = np.flatnonzero(e.layout.active)
      ids = {int(s): int(self._lut[i][L.SEG_FIRST_OBJECT + s]) for s in act}
      out.append({"fixed": [ids[s] for s in act if e.layout.fixed[s]],
                  "rigid": [ids[s] for s in act if not e.layout.fixed[s]]})
    return out

  # ------------------------------------------------------------------------ rendering
  def _render(self, layout, qpos, mode):
    return self._p.renderer.render_one(layout, qpos, mode)

  def _obs(self) -> dict:
    qpos = np.asarray(self._qpos)
    rgb = {v: [] for v in VIEWS}
    seg = {v: [] for v in VIEWS}
    for i, e in enumerate(self._ep_i):
      out = self._render(e.layout, qpos[i], "obs")
      for v in VIEWS:
        rgb[v].append(np.ascontiguousarray(np.moveaxis(out["rgb"][v], -1, 0)))
        seg[v].append(self._lut[i][out["segm"][v]])
    obs = {}
    if "rgb" in self.modalities:
      obs["rgb"] = {v: np.stack(rgb[v]) for v in VIEWS}
    if "segm" in self.modalities:
      obs["segm"] = {v: np.stack(seg[v]) for v in VIEWS}
    obs["ee"] = np.asarray(self._host.layout.ee, np.int64)
    return obs

  def _assets(self, e) -> dict:
    """§8.2 prompt_assets of one host episode."""
    out = {}
    for name, (kind, lay) in pr.placeholders(e).items():
      img = self._render(lay, None, kind)
      act = np.flatnonzero(lay.active)
      lut = np.full(256, L.SEG_EMPTY, np.uint8)
      first = 0 if kind == "object" else 2
      if kind == "scene":  # object images have no plane or table (§8.3)
        lut[[L.SEG_PLANE, L.SEG_TABLE]] = [L.SEG_PLANE, L.SEG_TABLE]
      for r, s in enumerate(act):
        lut[L.SEG_FIRST_OBJECT + s] = first + r
      info = [_obj_entry(first + r, lay.obj_type[s], lay.texture[s]) for r, s in enumerate(act)]
      out[name] = {"rgb": {v: np.ascontiguousarray(np.moveaxis(img["rgb"][v], -1, 0))
                           for v in VIEWS},
                   "segm": {**{v: lut[img["segm"][v]] for v in VIEWS},
                            "obj_info": info[0] if kind == "object" else info},
                   "placeholder_type": kind}
    return out


class _Oracle:
  """`env.task.oracle(env)`: `act(obs)` -> the oracle's action dict (obs is not needed)."""

  def __init__(self, env):
    self.env = env

  def act(self, obs=None) -> dict:
    return self.env.oracle_action()


class _TaskHandle:
  """`env.task`: the name, `oracle_max_steps` and `oracle(env)` harnesses use (§9.3)."""

  def __init__(self, env: "Env"):
    self._env = env
    self.task_name = env.task_name

  @property
  def oracle_max_steps(self) -> int:
    return self._env._b.oracle_max_steps[0]

  def oracle(self, env=None) -> _Oracle:
    return _Oracle(env or self._env)


def _unbatch(tree):
  return jax.tree.map(lambda x: x[0], tree)


class Env:
  """One VIMA-Bench env (§9.3): `reset() -> obs`, `step(action) -> (obs, 0.0, done, info)`,
  `prompt`, `prompt_assets`, `meta_info`, `action_space`, `task.oracle_max_steps`, `seed(s)`.

  obs = {"rgb": {"front", "top": uint8 [3, 128, 256]}, "segm": {...: uint8 [128, 256]}, "ee": int}
  (keys follow `modalities`)."""

  action_space = ACTION_SPACE

  def __init__(self, task_name, modalities=MODALITIES, task_kwargs=None, seed=None,
               backend="auto", executor="auto"):
    self.task_name = resolve_task(task_name)
    self._b = BatchEnv([self.task_name], modalities, task_kwargs, seed, backend, executor)
    self.task = _TaskHandle(self)

  executor = property(lambda self: self._b.executor)
  backend = property(lambda self: self._b.backend)
  modalities = property(lambda self: self._b.modalities)
  global_seed = property(lambda self: self._b.global_seed)

  def seed(self, seed=None):
    return self._b.seed(seed)

  def reset(self, key=None, include_oracle_goals: bool = False) -> dict:
    """-> obs. `key`: a raw uint32 [2] (or typed) key to sample instead of the seed stream."""
    k = None if key is None else jnp.asarray(key)[None]
    obs = self._b.reset(k, include_oracle_goals)
    return self._one_obs(obs)

  def step(self, action=None, skip_oracle: bool = True):
    a = None if action is None else {k: v[None] for k, v in validate_action(action).items()}
    obs, r, d, info = self._b.step(a, skip_oracle)
    return self._one_obs(obs), float(r[0]), bool(d[0]), {
        "prompt": info["prompt"][0], "success": bool(info["success"][0]),
        "failure": bool(info["failure"][0])}

  def _one_obs(self, obs):
    out = _unbatch({k: v for k, v in obs.items() if k != "ee"})
    out["ee"] = int(obs["ee"][0])
    return out

  def oracle_action(self) -> dict:
    return _unbatch(self._b.oracle_action())

  def get_prompt_and_assets(self):
    return self.prompt, self.prompt_assets

  prompt = property(lambda self: self._b.prompt[0])
  prompt_assets = property(lambda self: self._b.prompt_assets[0])
  meta_info = property(lambda self: self._b.meta_info[0])
  obj_ids = property(lambda self: self._b.obj_ids[0])

  def close(self):
    pass  # the compiled programs and the renderer are shared (cached) between envs


def make(task_name: str, modalities=MODALITIES, task_kwargs=None, seed=None, backend="auto",
         executor="auto") -> Env:
  """`vima_bench.make` equivalent. task_name: a short name or registry key (§0.2); task_kwargs:
  Config field overrides (e.g. `PARTITION_TO_SPECS["test"][partition][task]`); backend: "jax"
  (CPU/CI) or "warp" (GPU physics; "auto" picks by device); executor: "physics" | "kinematic"
  (idealised, no physics) | "auto" (physics)."""
  return Env(task_name, modalities, task_kwargs, seed, backend, executor)


def make_batch(task_names, num_envs: int | None = None, modalities=MODALITIES, task_kwargs=None,
               seed=None, backend="auto", executor="auto") -> BatchEnv:
  """A batch: `task_names` one name (repeated `num_envs` times) or a list of B names (mixed)."""
  names = [task_names] if isinstance(task_names, str) else list(task_names)
  if isinstance(task_names, str):
    names = names * int(num_envs or 1)
  elif num_envs is not None and num_envs != len(names):
    raise EnvError(f"num_envs={num_envs} but {len(names)} task names given")
  return BatchEnv(names, modalities, task_kwargs, seed, backend, executor)
