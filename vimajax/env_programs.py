"""The compiled programs behind `vimajax.env`: batched reset / step / oracle of one task set.

The task functions (`vimajax.tasks`, dispatched by a `vimajax.rollout.TaskSet`) and the executor
are pure functions on ONE env, batched by the vmaps of `Programs` (the physics executor alone
takes the batch: see `Programs`) and compiled once per (tasks, configs, executor, backend);
`programs` caches them, so every env made for a task set shares them. Executors: "physics"
(`vimajax.rollout.PhysicsExecutor`: `vimajax.primitives.batch_run` / `batch_run_mixed` in the MJX
world, JAX or Warp;
a failed primitive is reported as a timeout) or "kinematic" (`vimajax.tasks.kinematic.execute`,
idealised, no physics).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from vimajax import layout as L
from vimajax.env_spec import (ALL_TASKS, BACKENDS, EXECUTORS, MODALITIES, REGISTRY_KEYS, EnvError,
                              resolve_task)
from vimajax.tasks import base, kinematic


def task_configs(names, task_kwargs):
  """(unique names, their Configs): `task_kwargs` is one dict of Config overrides for every task,
  or {task name or registry key: overrides}; unknown fields raise EnvError naming the valid ones."""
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


def physics_available() -> bool:
  try:
    from vimajax import primitives as prim
  except ImportError:
    return False
  return hasattr(prim, "pick_place") and hasattr(prim, "push")


def resolve_options(modalities, backend, executor):
  """Validated (modalities tuple, backend, executor) with "auto" resolved."""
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
    executor = "physics" if physics_available() else "kinematic"
  return mods, backend, executor


@functools.lru_cache(maxsize=8)
def programs(names: tuple, cfgs: tuple, executor: str, backend: str, num_envs: int) -> "Programs":
  """The shared `Programs` of a task set (num_envs matters for warp only; pass 1 otherwise)."""
  return Programs(names, cfgs, executor, backend, num_envs)


class Programs:
  """The jitted batched reset / step / oracle of one task set, shared by every env made for it.

  Exec state per env: `vimajax.world.WorldState` (physics) or (obj_pos [S, 3], obj_quat [S, 4])
  (kinematic); `qpos` [nq] of the world is returned for rendering either way.

  Reset and oracle are one vmap of per-env functions. The step is written at batch level, as
  MJX-Warp needs (its contact buffer is shared by all worlds, so a per-env while_loop / cond over
  physics cannot run under vmap): the executor sees the batch, the task's evaluation after it is
  vmapped per env. Physics: `vimajax.rollout.PhysicsExecutor` (the eval rollout's executor:
  one `primitives.batch_run_mixed` loop when both end effectors are in use, in which each env runs
  the primitive of its end effector; envs stepped with no action get a NaN action and stand still),
  the same program on both backends. Kinematic: the per-env `vimajax.tasks.kinematic.execute`,
  vmapped.
  """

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
    # one end effector in the set: its executor only (a traced choice would run and compile both)
    ees = tuple(sorted({int(t.ee) for t in ts.tasks}))
    ee = ees[0] if len(ees) == 1 else None
    if executor == "physics":
      from vimajax import primitives as prim
      # model-derived gains: host work, done once here rather than in every batch_run trace
      physics = ro.PhysicsExecutor(w, prim.with_model(prim.PrimitiveConfig(), w.m, w.ix.arm_dof),
                                   ees)

    def poses(es):
      return w.object_poses(es) if executor == "physics" else es

    def qpos(ep, es):
      if executor == "physics":
        return es.data.qpos
      lay, (pos, quat) = ep.layout, es
      slots = jnp.where(lay.active[:, None], jnp.concatenate([pos, quat], -1),
                        w.slot_hold_pose(lay))
      return w.reset_qpos(lay).at[jnp.asarray(w.ix.slot_qpos)].set(slots)

    def reset(key, task_id, env_index, include):
      ep = ts.sample(key, task_id)
      es = (w.reset(ep.layout, world_id=env_index) if executor == "physics"
            else base.initial_object_pose(ep.layout))
      st = ts.init_state(ep)
      st, _, _ = ts.evaluate(ep, st, *poses(es), include)  # §9.3 the action-less step
      return ep, es, st, qpos(ep, es)

    def kinematic_one(es, ep, a, st):
      check = lambda s, p, q: ts.constraint_check(ep, s, p, q)
      pos, quat, st2 = kinematic.execute(ep, st, *es, a, check, ee=ee)
      return (pos, quat), st2

    def execute(es, ep, a, live, st):
      """BATCH [B]: -> (exec state, task state, primitive failed bool [B]); ~live envs stand
      still."""
      if executor == "physics":
        return physics.execute_info(es, ep, a, live, st, ts.constraint_check)
      es2, st2 = jax.vmap(kinematic_one)(es, ep, a, st)
      return ro._where(live, es2, es), ro._where(live, st2, st), jnp.zeros(live.shape, bool)

    def finish(ep, st2, es2, timeout, include):
      """ONE env after the executor: evaluate (a failed primitive leaves the task state)."""
      st3, s, f = ts.evaluate(ep, st2, *poses(es2), include)
      st3 = jax.tree.map(lambda x, y: jnp.where(timeout, x, y), st2, st3)
      return st3, s, f, qpos(ep, es2)

    def step(es, ep, st, a, moved, include):
      es2, st2, timeout = execute(es, ep, a, moved, st)
      st3, s, f, q = jax.vmap(functools.partial(finish, include=include))(ep, st2, es2, timeout)
      return es2, st3, s, f, timeout, q

    def oracle(key, ep, st, es):
      return ts.oracle(key, ep, st, *poses(es))

    def batch_reset(keys, task_ids, env_index, include):
      return jax.vmap(functools.partial(reset, include=include))(keys, task_ids, env_index)

    self._fns = dict(reset=batch_reset, step=step)
    self._jit = {}
    self.oracle = jax.jit(jax.vmap(oracle))

  def fn(self, name: str, include_oracle_goals: bool):
    """jit of the batched reset | step with `include_oracle_goals` static (compiled on first use).

    reset(keys uint32 [B, 2], task_ids int32 [B], env_index int32 [B]) -> (episode, exec state,
    task state, qpos); step(exec state, episode, task state, Action, moved bool [B]) ->
    (exec state, task state, success, failure, timeout, qpos), all with a leading B axis."""
    k = (name, bool(include_oracle_goals))
    if k not in self._jit:
      self._jit[k] = jax.jit(functools.partial(self._fns[name], include=bool(include_oracle_goals)))
    return self._jit[k]

  @property
  def renderer(self):
    if self._renderer is None:
      import atexit
      from vimajax.render import CpuRenderer
      self._renderer = CpuRenderer(self.world)
      atexit.register(self._renderer.close)  # before EGL itself is torn down at exit
    return self._renderer
