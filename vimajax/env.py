"""A VIMA-Bench-compatible API (vima-bench §8-§9): `make(task)` returns a Gym-style env whose
`reset`, `prompt`, `prompt_assets`, `step(action_dict)`, `meta_info`, `action_space` and
`task.oracle_max_steps` follow VIMA-Bench, so agents written against it run unchanged;
`make_batch(tasks, num_envs)` gives the same dicts with a leading batch axis.

Under the hood everything is a batch: the compiled programs of `vimajax.env_programs` (compiled
once per tasks / configs / executor / backend) serve every env of a task set, and a single env is a
batch of one. A step is vmapped per-env task code around a batch-level executor (the physics one
is `vimajax.rollout.PhysicsExecutor`, `primitives.batch_run` or `batch_run_mixed`), the form MJX-Warp needs; with
`MJX_WARP_ENABLED=true` backend="warp" also runs on the CPU (tests/test_env_warp.py). Observations and prompt images are drawn on the host with
`vimajax.render.CpuRenderer` (every backend; the GPU batch renderer is not wired in yet) and put in
VIMA's structure by `vimajax.env_obs`. Names, partitions, the action space and the errors live in
`vimajax.env_spec`; this module re-exports them.

Executors: "physics" (`vimajax.primitives` pick-place / push in the MJX world; a failed primitive
ends the episode with done=True, like VIMA's motion timeout) or "kinematic", an IDEALISED executor
(`vimajax.tasks.kinematic`: the picked object teleports rigidly; no physics) for fast CPU tests.
"auto" picks physics. Seeds: the n-th reset after `seed(s)` samples from
fold_in(fold_in(fold_in(PRNGKey(s), task_id), env_index), n); `reset(key=...)` samples a given key
(e.g. `vimajax.tasks.episode_key(task, level, i)`, the key of dataset / evaluation episodes).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vimajax import env_obs
from vimajax import layout as L
from vimajax.env_programs import programs, resolve_options, task_configs
from vimajax.env_spec import (  # noqa: F401
    ACTION_KEYS, ACTION_SPACE, ALL_PARTITIONS, BACKENDS, EXECUTORS, GROUPS, MODALITIES,
    PARTITION_TO_SPECS, POS_HIGH, POS_LOW, REGISTRY_KEYS, VIEWS, ActionError, Box, EnvError,
    SamplingError, UnknownPartitionError, UnknownTaskError, partition_kwargs, partition_level,
    resolve_task, validate_action)
from vimajax.tasks import ALL_TASKS, base, prompts as pr


class BatchEnv:
  """`num_envs` VIMA envs stepped together: every dict of `Env` with a leading batch axis
  (obs arrays [B, ...], `ee` int [B], reward float32 [B], done / success / failure bool [B]);
  `prompt`, `prompt_assets` and `meta_info` are lists of B per-env values. Envs of a mixed-task
  batch share one compiled program (`lax.switch` on the task id)."""

  def __init__(self, task_names, modalities=MODALITIES, task_kwargs=None, seed=None,
               backend="auto", executor="auto"):
    self.modalities, self.backend, self.executor = resolve_options(modalities, backend, executor)
    self.task_names = tuple(resolve_task(n) for n in task_names)
    if not self.task_names:
      raise EnvError("a batch needs at least one env")
    self.num_envs = len(self.task_names)
    uniq, cfgs = task_configs(self.task_names, task_kwargs)
    self._cfg = dict(zip(uniq, cfgs))
    self._p = programs(uniq, cfgs, self.executor, self.backend,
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
    env_index = jnp.arange(self.num_envs, dtype=jnp.int32)  # the warp world id of each env
    ep, es, st, qpos = self._p.fn("reset", include_oracle_goals)(keys, self._tids, env_index)
    ok = np.asarray(ep.ok)
    if not ok.all():
      bad = [f"env {i} ({self.task_names[i]})" for i in np.flatnonzero(~ok)]
      raise SamplingError(f"sampling failed for {', '.join(bad)} with seed {self._seed}: call "
                          f"reset() again (the stream moves on) or pick another seed")
    self._keys, self._ep, self._es, self._st, self._qpos = keys, ep, es, st, qpos
    self._n_step = 0
    host = pr.to_host(ep)
    self._ep_i = [jax.tree.map(lambda x: x[i], host) for i in range(self.num_envs)]
    from vimajax.tasks import get_task
    self._lut = [env_obs.seg_lut(np.asarray(e.layout.active), env_obs.first_object_id(e.layout))
                 for e in self._ep_i]
    self.prompt = [get_task(n).prompt(e) for n, e in zip(self.task_names, self._ep_i)]
    self.prompt_assets = [env_obs.prompt_assets(self._render, e) for e in self._ep_i]
    self.meta_info = [env_obs.meta_info(e.layout, self.modalities, self._seed)
                      for e in self._ep_i]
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
    return env_obs.observation(self._render, [e.layout for e in self._ep_i], self._lut,
                               np.asarray(self._qpos), self.modalities)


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
