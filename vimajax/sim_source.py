"""The simulator episode source of `python -m vimajax.gen` (gen.SIM_HOOK -> make_episode_source).

For a batch of `schema.EpisodeRequest`s: sample each episode from `episode_key(task, level, attempt,
seed)` (the request's partition -> level), run the ORACLE through the one compiled rollout of
`vimajax.rollout` in data-generation mode (include_oracle_goals=True, bonus_steps=0,
construction_limit=False), then render the observation frames at reset and after every executed
step from the recorded object poses, and the prompt assets of the episode's PromptSpec (object /
scene images, as `policy.build_prompts` does).

Backends (`backend`): "jax" (MJX-JAX world, `render.CpuRenderer` on the host, object views cut on
the host by the writer) or "warp" (MJX-Warp world sized for `num_envs`, `render.WarpRenderer` on the
device in chunks of `num_envs` images, object views cut on the device by
`data.objects.object_views_jax`, bit-identical to the host rule); "auto" = warp when JAX runs on a
GPU, else jax. Executors: "kinematic" (idealised pick-place / push, the CPU default) or "physics"
(MJX primitives, the default for warp and on a GPU). The executor is part of `source.name`
("sim-kinematic" / "sim-physics"), which gen stores in the dataset identity.

Only the frames and assets an episode uses are rendered and kept; the image fields of the output are
`PerEpisode` views that pad one episode on access, so a 16k-env batch fits in host memory.
A call takes up to `capacity` = num_envs x `queue` requests. With queue > 1 (the physics default,
`default_queue`) they run through the num_envs env slots of `vimajax.rollout_queue` (a slot whose
episode ended takes the next request), else in lockstep (one request per slot, until the last env
is done). Calls are padded to `capacity` (copies of the last request, never run: `count` tells
the runner) and a program compiled for a task set also serves any subset of it; each episode's result
depends only on its own request, so the queue does not change the data (tested).
`timings` accumulates seconds per phase (rollout = oracle + physics, render, host) for benchmarks.

The argument checks (`resolve_impl`, `default_executor`, `default_queue`, `SimSourceError`) live in
`vimajax.sim_config`, `PerEpisode` in `vimajax.per_episode`; this module re-exports them.
"""
from __future__ import annotations

import collections
import functools
import time

from vimajax.headless import default_gl

default_gl()  # before mujoco is imported: egl, osmesa or off

import jax
import jax.numpy as jnp
import numpy as np

from vimajax.data import schema
from vimajax.layout import SEG_FIRST_OBJECT
from vimajax.per_episode import PerEpisode  # noqa: F401
from vimajax.sim_config import (BACKENDS, EXECUTORS, MAX_CALL_EPISODES,  # noqa: F401
                                SimSourceError, default_executor, default_queue, resolve_impl)

VIEW_KEYS = ("bbox", "crop", "mask", "index")


def world_qpos(world, layout, pos, quat):
  """Traced, one env: world qpos with the active slots at pos [S, 3] / quat [S, 4] (w, x, y, z),
  the others parked (the rule of `policy.CpuObserver.qpos`)."""
  hold = world.slot_hold_pose(layout)
  slots = jnp.where(layout.active[:, None], jnp.concatenate([pos, quat], -1), hold)
  return world.reset_qpos(layout).at[jnp.asarray(world.ix.slot_qpos)].set(slots)


def request_keys(jobs, level: str):
  """Raw keys uint32 [N, 2] of `episode_key(task, level, attempt, seed)` for jobs [(task, attempt,
  seed)]: one vmapped call per (task, seed) instead of N dispatches."""
  out = np.zeros((len(jobs), 2), np.uint32)
  groups = {}
  for i, (t, a, s) in enumerate(jobs):
    groups.setdefault((t, int(s)), []).append((i, int(a)))
  for (t, s), ia in groups.items():
    idx = np.asarray([i for i, _ in ia])
    att = jnp.asarray([a for _, a in ia], jnp.int32)
    out[idx] = np.asarray(_keys_fn(t, level, s)(att))
  return out


@functools.lru_cache(maxsize=None)
def _keys_fn(task, level, seed):
  from vimajax.tasks import episode_key
  return jax.jit(jax.vmap(lambda a: episode_key(task, level, a, seed)))


class SimSource(schema.EpisodeSource):
  """Oracle demonstrations from the simulator (see module docstring)."""
  synthetic = False

  def __init__(self, cfg: schema.DataConfig, num_envs: int, backend: str = "auto",
               executor: str | None = None, queue: int | None = None):
    super().__init__(cfg, num_envs, backend)
    self.impl = resolve_impl(backend)
    executor = executor or default_executor(backend)
    if executor not in EXECUTORS:
      raise SimSourceError(f"unknown executor {executor!r}; valid: {', '.join(EXECUTORS)}")
    self.executor = executor
    self.queue = default_queue(executor, num_envs) if queue is None else int(queue)
    if self.queue < 1:
      raise SimSourceError(f"queue must be >= 1 (episodes per env slot per call); got {queue}")
    self.capacity = num_envs * self.queue
    self.name = f"sim-{executor}"
    self._world = self._renderer = None
    self._programs = {}
    self.timings = collections.Counter()

  # ------------------------------------------------------------------ lazily built pieces
  @property
  def world(self):
    if self._world is None:
      from vimajax.world import World, WorldConfig
      n = self.num_envs if self.impl == "warp" else 1
      self._world = World(WorldConfig(impl=self.impl, num_envs=n))
    return self._world

  @property
  def renderer(self):
    if self._renderer is None:
      from vimajax import sim_render
      cls = sim_render.WarpItems if self.impl == "warp" else sim_render.CpuItems
      self._renderer = cls(self.world, self.num_envs, self.cfg)
    return self._renderer

  def with_queue(self, queue: int) -> "SimSource":
    """A source with another queue on this one's world and renderer (no second MJX-Warp world or
    render buffers; programs are compiled anew). Close only one of the two."""
    other = SimSource(self.cfg, self.num_envs, self.backend, self.executor, queue)
    other._world, other._renderer = self._world, self._renderer
    return other

  def close(self):
    if self._renderer is not None:
      self._renderer.close()
      self._renderer = None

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
      ex = R.KinematicExecutor() if self.executor == "kinematic" else R.PhysicsExecutor(self.world)
      from vimajax.rollout_queue import make_runner
      roll = make_runner(ts, oracle_policy(ts), ex, num_envs=self.num_envs, queue=self.queue,
                         include_oracle_goals=True)
      w = self.world
      qpos = jax.jit(jax.vmap(jax.vmap(functools.partial(world_qpos, w), (None, 0, 0))))
      # one sampler call per task and batch of an even task mix, and one compile per task
      share = -(-self.capacity // len(names))
      sampler = R.make_sampler(ts, chunk=1 << (share - 1).bit_length())
      self._programs[k] = (ts, sampler, roll, qpos)
    return self._programs[k]

  # ------------------------------------------------------------------ the source interface
  def generate(self, requests):
    requests = list(requests)
    if not requests:
      raise SimSourceError("generate needs at least one request")
    if len(requests) > self.capacity:
      raise SimSourceError(f"{len(requests)} requests > capacity={self.capacity} (num_envs="
                           f"{self.num_envs} x queue={self.queue})")
    levels = {r.level for r in requests}
    if len(levels) != 1:
      raise SimSourceError(f"one partition per batch, got levels {sorted(levels)}")
    level = levels.pop()
    names = tuple(sorted({r.task for r in requests}, key=schema.TASK_NAMES.index))
    ts, sampler, roll, qpos_fn = self._program(names, level)
    t0 = time.perf_counter()
    n = len(requests)
    padded = requests + [requests[-1]] * (self.capacity - n)
    keys = jnp.asarray(request_keys([(r.task, r.attempt, r.seed) for r in padded], level))
    tids = jnp.asarray([ts.task_id(r.task) for r in padded], jnp.int32)
    eps = jax.block_until_ready(sampler(keys, tids))
    t_sampled = time.perf_counter()
    rkeys = jax.vmap(lambda k: jax.random.fold_in(k, 0x5EED))(keys)
    rec = jax.block_until_ready(roll(eps, None, rkeys, n))
    t_rolled = time.perf_counter()
    qpos = qpos_fn(eps.layout, rec.obj_pos, rec.obj_quat)  # [B, T + 1, nq]
    host = lambda t: jax.tree.map(np.asarray, jax.device_get(t))
    eps, rec, qpos = host(eps), host(rec), np.asarray(qpos)
    t1 = time.perf_counter()
    self.timings["rollout"] += t1 - t0  # sampling + rollout + fetch; the parts:
    self.timings["rollout_sample"] += t_sampled - t0
    self.timings["rollout_fetch"] += t1 - t_rolled
    per = [self._plan_one(ts, ep, r) for ep, r in zip(_unstack(eps, n), _unstack(rec, n))]
    t2 = time.perf_counter()
    out = self._assemble(per, eps, qpos)
    self.timings["render"] += self.renderer.last_render_s
    for k, v in getattr(self.renderer, "last_parts", {}).items():
      self.timings[f"render_{k}"] += v
    self.timings["host"] += (t2 - t1) + (time.perf_counter() - t2 - self.renderer.last_render_s)
    self.timings["batches"] += 1
    return out

  @functools.lru_cache(maxsize=1)
  def _specs(self):
    specs = schema.field_specs(schema.DataConfig(**{**self.cfg.to_json(), "store_rgb": True}))
    return specs, [k for k in schema.SOURCE_FIELDS if k not in _IMAGE_FIELDS]

  def _plan_one(self, ts, ep, rec) -> dict:
    """One host episode + its Records -> its small SOURCE_FIELDS and the images it needs."""
    from vimajax.tasks import prompts as pr
    cfg = self.cfg
    specs, small = self._specs()
    e = {k: np.zeros(specs[k].shape, specs[k].dtype) for k in small}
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
    n = min(steps, rec.acted.shape[0])
    for k in schema.ACTION_KEYS:  # actions as executed (clipped) and per-step flags
      e[k][:n] = getattr(rec.action, k)[:n]
    e["step_success"][:n] = rec.success[:n] & rec.acted[:n]
    e["step_failure"][:n] = rec.failure[:n] & rec.acted[:n]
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
    assets = []
    for a, nm in enumerate(order):
      p = by_name[nm]
      kind = int(spec.kind[p])
      pl = jax.tree.map(lambda x: x[p], spec.layout)
      e["asset_name"][a] = schema.placeholder_id(nm)
      e["asset_type"][a] = schema.ASSET_OBJECT if kind == pr.OBJECT else schema.ASSET_SCENE
      ids = SEG_FIRST_OBJECT + np.flatnonzero(pl.active)
      e["asset_obj_ids"][a, :len(ids)] = ids
      assets.append((pl, pr.KIND_NAMES[kind], e["asset_obj_ids"][a].copy()))
    for k in small:
      e[k] = np.asarray(e[k], specs[k].dtype).reshape(specs[k].shape)
    # observation frames at reset and after every executed step (none for a failed sampling)
    e["_frames"] = n + 1 if bool(ep.ok) else 0
    e["_frame_ids"] = np.where(lay.active, SEG_FIRST_OBJECT + np.arange(S), -1)
    e["_assets"], e["prompt"], e["_layout"] = assets, prompt, lay
    return e

  def _assemble(self, per, eps, qpos) -> dict:
    """Render every needed image in one pass -> the batch dict (images as PerEpisode views)."""
    cfg = self.cfg
    items, owners = [], []  # (layout, qpos or None, mode, ids); owner (b, "frame"|"asset", j)
    for b, e in enumerate(per):
      lay = e["_layout"]
      for t in range(e["_frames"]):
        items.append((lay, qpos[b, t], "obs", e["_frame_ids"]))
        owners.append((b, 0, t))
      for a, (pl, mode, ids) in enumerate(e["_assets"]):
        items.append((pl, None, mode, ids))
        owners.append((b, 1, a))
    frame_rgb = cfg.store_rgb or not self.renderer.device_views
    out = self.renderer.render(items, need_rgb=[o[1] == 1 or frame_rgb for o in owners])
    idx = [([], []) for _ in per]
    for i, (b, which, _) in enumerate(owners):
      idx[b][which].append(i)
    F, P, V, S, C = cfg.t_max + 1, cfg.max_assets, len(schema.VIEWS), cfg.max_objects, cfg.crop
    H, W = cfg.height, cfg.width
    fr = [i[0] for i in idx]
    asr = [i[1] for i in idx]
    res = {k: np.stack([e[k] for e in per]) for k in per[0]
           if k in schema.SOURCE_FIELDS and k not in _IMAGE_FIELDS}
    res["prompt"] = [e["prompt"] for e in per]
    rgb_rows = out["rgb_row"]
    res["seg"] = PerEpisode(out["seg"], fr, (F, V, H, W))
    res["asset_seg"] = PerEpisode(out["seg"], asr, (P, V, H, W))
    res["asset_rgb"] = PerEpisode(out["rgb"], [[rgb_rows[i] for i in r] for r in asr], (P, V, H, W, 3))
    if frame_rgb:
      res["rgb"] = PerEpisode(out["rgb"], [[rgb_rows[i] for i in r] for r in fr], (F, V, H, W, 3))
    if self.renderer.device_views:
      shapes = {"bbox": (V, S, 4), "crop": (V, S, C, C, 3), "mask": (V, S), "index": (V, S)}
      for k in VIEW_KEYS:
        fill = -1 if k == "index" else 0
        res[f"obj_{k}" if k != "mask" else "obj_mask"] = PerEpisode(out[k], fr, (F,) + shapes[k], fill)
        name = {"bbox": "asset_bbox", "crop": "asset_crop", "mask": "asset_obj_mask",
                "index": "asset_obj_index"}[k]
        res[name] = PerEpisode(out[k], asr, (P,) + shapes[k], fill)
    return res


_IMAGE_FIELDS = ("rgb", "seg", "asset_rgb", "asset_seg")


def _unstack(tree, n: int) -> list:
  """A host pytree with a leading batch axis -> its first n items, each the tree of x[b] views
  (what jax.tree.map(lambda x: x[b], tree) gives, with one flatten for the batch)."""
  leaves, treedef = jax.tree.flatten(tree)
  rows = [list(x[:n]) for x in leaves]
  return [jax.tree.unflatten(treedef, [r[b] for r in rows]) for b in range(n)]


def make_episode_source(cfg: schema.DataConfig, num_envs: int, backend: str = "auto",
                        executor: str | None = None, queue: int | None = None) -> SimSource:
  """gen.SIM_HOOK factory: the simulator source (executor None: `default_executor(backend)`;
  queue None: `default_queue`)."""
  return SimSource(cfg, num_envs, backend, executor, queue)
