"""The simulator episode source of `python -m vimajax.gen` (gen.SIM_HOOK -> make_episode_source).

For a batch of `schema.EpisodeRequest`s: sample each episode from `episode_key(task, level, attempt,
seed)` (the request's partition -> level), run the ORACLE through the one compiled rollout of
`vimajax.rollout` in data-generation mode (include_oracle_goals=True, bonus_steps=0,
construction_limit=False), then on the host render the observation frames at reset and after every
executed step from the recorded object poses, and the prompt assets of the episode's PromptSpec
(object / scene images, as `policy.build_prompts` does), with `vimajax.render.CpuRenderer`.
Everything in `schema.SOURCE_FIELDS` is returned with the synthetic source's shapes and dtypes; the
writer (`data.store.pack_episode`) derives the object views (`data.objects`), prompt pieces and
action bins from them.

Executors: "kinematic" (idealised pick-place / push, the CPU default) or "physics" (MJX primitives,
the default when JAX runs on a GPU). The executor is part of `source.name` ("sim-kinematic" /
"sim-physics"), which gen stores in the dataset identity / manifest and summary.
Rendering is always the CPU renderer here (the WarpRenderer path is not wired in yet).

Batches are padded to `num_envs` (copies of the last request, discarded) and a program compiled for
a task set also serves any subset of it (gen's later rounds), so one program serves every round;
each env's result depends only on its own request.
"""
from __future__ import annotations

import concurrent.futures
import functools
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; read when mujoco is imported

import jax
import jax.numpy as jnp
import numpy as np

from vimajax.data import schema
from vimajax.layout import SEG_FIRST_OBJECT

EXECUTORS = ("kinematic", "physics")


class SimSourceError(ValueError):
  """Bad simulator-source arguments."""


def default_executor(backend: str) -> str:
  """'physics' on GPU backends (warp, or auto/jax with JAX on a GPU), else 'kinematic'."""
  if backend == "warp":
    return "physics"
  return "physics" if jax.default_backend() == "gpu" else "kinematic"


def world_qpos(world, layout, pos, quat):
  """Traced, one env: world qpos with the active slots at pos [S, 3] / quat [S, 4] (w, x, y, z),
  the others parked (the rule of `policy.CpuObserver.qpos`)."""
  hold = world.slot_hold_pose(layout)
  slots = jnp.where(layout.active[:, None], jnp.concatenate([pos, quat], -1), hold)
  return world.reset_qpos(layout).at[jnp.asarray(world.ix.slot_qpos)].set(slots)


class SimSource(schema.EpisodeSource):
  """Oracle demonstrations from the simulator (see module docstring)."""
  synthetic = False

  def __init__(self, cfg: schema.DataConfig, num_envs: int, backend: str = "auto",
               executor: str | None = None):
    super().__init__(cfg, num_envs, backend)
    executor = executor or default_executor(backend)
    if executor not in EXECUTORS:
      raise SimSourceError(f"unknown executor {executor!r}; valid: {', '.join(EXECUTORS)}")
    self.executor = executor
    self.name = f"sim-{executor}"
    self._world = None
    self._pool = None
    self._renderer = None
    self._programs = {}

  # ------------------------------------------------------------------ lazily built pieces
  @property
  def world(self):
    if self._world is None:
      from vimajax.world import World, WorldConfig
      self._world = World(WorldConfig())
    return self._world

  def _render(self, layout, qpos, mode):
    """Host render on the renderer's private thread (its GL context lives there)."""
    if self._pool is None:
      from vimajax.render import CpuRenderer
      self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="sim-source-render")
      self._renderer = self._pool.submit(CpuRenderer, self.world, self.cfg.height,
                                         self.cfg.width).result()
    out = self._pool.submit(self._renderer.render_one, layout, qpos, mode).result()
    rgb = np.stack([out["rgb"][v] for v in schema.VIEWS])
    seg = np.stack([out["segm"][v] for v in schema.VIEWS])
    return rgb, seg

  def close(self):
    if self._pool is not None:
      self._pool.submit(self._renderer.close).result()
      self._pool.shutdown()
      self._pool = self._renderer = None

  def _program(self, names: tuple[str, ...], level: str):
    """(taskset, sampler, rollout, qpos_fn) for one task set and level, built once."""
    for (have, lvl), prog in self._programs.items():  # a superset serves (no recompile)
      if lvl == level and set(names) <= set(have):
        return prog
    k = (names, level)
    if k not in self._programs:
      from vimajax import rollout as R
      from vimajax.policy import oracle_policy
      ts = R.TaskSet(names, level, bonus_steps=0, construction_limit=False)
      if self.executor == "kinematic":
        ex = R.KinematicExecutor()
      else:
        ex = R.PhysicsExecutor(self.world)
      roll = R.make_rollout(ts, oracle_policy(ts), ex, include_oracle_goals=True)
      w = self.world
      qpos = jax.jit(jax.vmap(jax.vmap(functools.partial(world_qpos, w), (None, 0, 0))))
      self._programs[k] = (ts, R.make_sampler(ts), roll, qpos)
    return self._programs[k]

  # ------------------------------------------------------------------ the source interface
  def generate(self, requests):
    requests = list(requests)
    if not requests:
      raise SimSourceError("generate needs at least one request")
    if len(requests) > self.num_envs:
      raise SimSourceError(f"{len(requests)} requests > num_envs={self.num_envs}")
    levels = {r.level for r in requests}
    if len(levels) != 1:
      raise SimSourceError(f"one partition per batch, got levels {sorted(levels)}")
    from vimajax.tasks import episode_key
    level = levels.pop()
    names = tuple(sorted({r.task for r in requests}, key=schema.TASK_NAMES.index))
    ts, sampler, roll, qpos_fn = self._program(names, level)
    padded = requests + [requests[-1]] * (self.num_envs - len(requests))
    keys = jnp.stack([episode_key(r.task, level, r.attempt, r.seed) for r in padded])
    tids = jnp.asarray([ts.task_id(r.task) for r in padded], jnp.int32)
    eps = sampler(keys, tids)
    rkeys = jax.vmap(lambda k: jax.random.fold_in(k, 0x5EED))(keys)
    rec = roll(eps, None, rkeys)
    qpos = qpos_fn(eps.layout, rec.obj_pos, rec.obj_quat)  # [B, T + 1, nq]
    host = lambda t: jax.tree.map(np.asarray, jax.device_get(t))
    eps, rec, qpos = host(eps), host(rec), np.asarray(qpos)
    out = [self._one(ts, jax.tree.map(lambda x: x[b], eps), jax.tree.map(lambda x: x[b], rec),
                     qpos[b]) for b in range(len(requests))]
    res = {k: np.stack([e[k] for e in out]) for k in schema.SOURCE_FIELDS}
    res["prompt"] = [e["prompt"] for e in out]
    return res

  def _one(self, ts, ep, rec, qpos) -> dict:
    """One host episode + its Records -> the SOURCE_FIELDS of one episode."""
    from vimajax.tasks import prompts as pr
    cfg = self.cfg
    specs = schema.field_specs(schema.DataConfig(**{**cfg.to_json(), "store_rgb": True}))
    e = {k: np.zeros(specs[k].shape, specs[k].dtype) for k in schema.SOURCE_FIELDS}
    lay = ep.layout
    S = cfg.max_objects
    if lay.active.shape[0] != S:
      raise SimSourceError(f"layout has {lay.active.shape[0]} slots, config max_objects={S}")
    steps = int(rec.steps)
    ok = bool(ep.ok) and bool(rec.final_success) and not bool(rec.final_failure)
    ok = ok and 1 <= steps <= cfg.t_max
    steps = min(max(steps, 1), cfg.t_max)
    e["success"], e["num_steps"], e["ee"] = ok, steps, int(lay.ee)
    e["obj_type"], e["obj_texture"], e["obj_size"] = lay.obj_type, lay.texture, lay.size
    e["obj_fixed"], e["obj_active"] = lay.fixed, lay.active
    # actions (as executed: clipped) and per-step flags
    n = min(steps, rec.acted.shape[0])
    for k in schema.ACTION_KEYS:
      e[k][:n] = getattr(rec.action, k)[:n]
    e["step_success"][:n] = rec.success[:n] & rec.acted[:n]
    e["step_failure"][:n] = rec.failure[:n] & rec.acted[:n]
    # observation frames at reset and after every executed step
    if bool(ep.ok):
      for t in range(n + 1):
        e["rgb"][t], e["seg"][t] = self._render(lay, qpos[t], "obs")
    # prompt and its assets, one slot per distinct placeholder in order of first use
    prompt = ts.prompt(ep) if bool(ep.ok) else ""
    spec = ep.prompt
    by_name = {}
    for p, nm in enumerate(spec.names):
      if nm >= 0 and int(spec.kind[p]) != pr.NONE:
        by_name.setdefault(pr.PLACEHOLDER_NAMES[int(nm)], p)
    order = [nm for kind, nm in pr.prompt_pieces(prompt, list(by_name)) if kind == "image"]
    order = list(dict.fromkeys(order))
    if len(order) > cfg.max_assets:
      raise SimSourceError(f"{len(order)} prompt images > max_assets={cfg.max_assets}")
    e["asset_name"][:], e["asset_type"][:], e["asset_obj_ids"][:] = -1, schema.ASSET_NONE, -1
    for a, nm in enumerate(order):
      p = by_name[nm]
      kind = int(spec.kind[p])
      pl = jax.tree.map(lambda x: x[p], spec.layout)
      e["asset_name"][a] = schema.placeholder_id(nm)
      e["asset_type"][a] = schema.ASSET_OBJECT if kind == pr.OBJECT else schema.ASSET_SCENE
      e["asset_rgb"][a], e["asset_seg"][a] = self._render(pl, None, pr.KIND_NAMES[kind])
      ids = SEG_FIRST_OBJECT + np.flatnonzero(pl.active)
      e["asset_obj_ids"][a, :len(ids)] = ids
    e = {k: np.asarray(e[k], specs[k].dtype).reshape(specs[k].shape) for k in schema.SOURCE_FIELDS}
    e["prompt"] = prompt
    return e


def make_episode_source(cfg: schema.DataConfig, num_envs: int, backend: str = "auto",
                        executor: str | None = None) -> SimSource:
  """gen.SIM_HOOK factory: the simulator source (executor None: `default_executor(backend)`)."""
  return SimSource(cfg, num_envs, backend, executor)
