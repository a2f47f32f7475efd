"""Pick-place primitive: success rate, physics steps and throughput over random trials per object type.

    python -m benchmarks.primitives --backend jax --num-envs 4 --trials 8 --types "block,letter A"
    python -m benchmarks.primitives --backend warp --num-envs 4096 --trials 1000    # GPU, issue 3

Each trial: one movable object at a random pose (x in [0.3, 0.7], y in [-0.4, 0.4], any yaw),
picked at its centre with a random tool yaw and placed at a random pose. Success: the object ends
within 1 cm and 5 degrees (modulo its symmetry) of the commanded pose and the primitive neither
failed nor timed out. Compilation and steady state are timed separately; rows go to
benchmarks/results.csv (success %, mean / max steps, primitives/s).
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import results
from vimajax import layout as L
from vimajax import primitives as P
from vimajax.assets import encyclopedia as E
from vimajax.world import World, WorldConfig

BACKENDS = ("jax", "warp")


def default_types() -> list[str]:
  return [o.name for o in E.OBJECTS if o.movable and o.kind in ("kit", "box")]


def _fix_slot_ipos(world):
  # TODO(world): remove once scene.py compiles slot bodies with body_ipos = 0 (see report).
  if np.abs(np.asarray(world.m.body_ipos)[world.ix.slot_body]).max() > 0:
    world.m.body_ipos[world.ix.slot_body] = 0.0
    world.mx = world.mx.replace(body_ipos=jnp.asarray(world.m.body_ipos, world.mx.body_ipos.dtype))


def trials(key, type_id: int, n: int, num_slots: int):
  """n random (layout, action, target xy, target yaw) for one object type, as batched pytrees."""
  o = E.OBJECTS[type_id]
  k = jax.random.split(key, 6)
  xy0 = jax.random.uniform(k[0], (n, 2), minval=jnp.array([0.3, -0.4]), maxval=jnp.array([0.7, 0.4]))
  xy1 = jax.random.uniform(k[1], (n, 2), minval=jnp.array([0.3, -0.4]), maxval=jnp.array([0.7, 0.4]))
  yaw = jax.random.uniform(k[2], (n,), minval=-np.pi, maxval=np.pi)
  y0 = jax.random.uniform(k[3], (n,), minval=-np.pi, maxval=np.pi)
  y1 = jax.random.uniform(k[4], (n,), minval=-np.pi, maxval=np.pi)
  size = jnp.asarray(o.size_high if o.size_follows_sample else o.extent, jnp.float32)
  base = L.Layout.empty(num_slots)

  def one(xy, w):
    return base.replace(
        obj_type=base.obj_type.at[0].set(type_id), size=base.size.at[0].set(size),
        pos=base.pos.at[0].set(jnp.concatenate([xy, size[2:] / 2])), yaw=base.yaw.at[0].set(w),
        active=base.active.at[0].set(True), ee=jnp.asarray(L.SUCTION, jnp.int32))

  quat = lambda a: jnp.stack([0 * a, 0 * a, jnp.sin(a / 2), jnp.cos(a / 2)], -1)
  layouts = jax.vmap(one)(xy0, yaw)
  action = dict(pose0_position=xy0, pose0_rotation=quat(y0), pose1_position=xy1,
                pose1_rotation=quat(y1))
  return layouts, action, xy1, yaw + y1 - y0


def run(backend: str, num_envs: int, num_trials: int, types: list[str], seed: int = 0):
  if backend not in BACKENDS:
    raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
  names = {o.name: i for i, o in enumerate(E.OBJECTS)}
  bad = [t for t in types if t not in names]
  if bad:
    raise ValueError(f"unknown object types {bad}; valid: {', '.join(default_types())}")
  world = World(WorldConfig(impl=backend, num_envs=num_envs))
  _fix_slot_ipos(world)
  prim = jax.jit(jax.vmap(lambda s, a: P.pick_place(world, s, a)))
  poses = jax.jit(jax.vmap(world.object_poses))
  cfg = dict(trials=num_trials, seed=seed)
  for name in types:
    t = names[name]
    sym = E.OBJECTS[t].symmetry
    ok_all, steps_all, secs = [], [], 0.0
    for b in range(0, num_trials, num_envs):
      key = jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), t), b)
      lay, act, xy1, yaw1 = trials(key, t, num_envs, world.ix.num_slots)
      state = world.batch_reset(lay)
      if b == 0:
        t0 = time.perf_counter()
        jax.block_until_ready(prim(state, act))
        results.append("primitives", f"compile+first pick_place ({name})",
                       time.perf_counter() - t0, "s", backend=backend, num_envs=num_envs,
                       config=cfg)
      t0 = time.perf_counter()
      out, info = jax.block_until_ready(prim(state, act))
      secs += time.perf_counter() - t0
      pos, quat = poses(out)
      w, z = quat[:, 0, 0], quat[:, 0, 3]
      got_yaw = 2 * jnp.arctan2(z, w)
      d = jnp.mod(got_yaw - yaw1, sym if sym > 0 else 2 * np.pi)
      d = jnp.minimum(d, (sym if sym > 0 else 2 * np.pi) - d) * (sym > 0)
      ok = (jnp.linalg.norm(pos[:, 0, :2] - xy1, axis=-1) < 0.01) & (d < np.deg2rad(5.0))
      ok = ok & ~info.failed
      ok_all.append(np.asarray(ok))
      steps_all.append(np.asarray(info.steps))
    ok_all, steps_all = np.concatenate(ok_all)[:num_trials], np.concatenate(steps_all)[:num_trials]
    c = dict(cfg, object=name)
    results.append("primitives", "pick_place success", 100.0 * ok_all.mean(), "%",
                   backend=backend, num_envs=num_envs, config=c)
    results.append("primitives", "pick_place mean steps", float(steps_all.mean()), "steps",
                   backend=backend, num_envs=num_envs, config=c)
    results.append("primitives", "pick_place max steps", float(steps_all.max()), "steps",
                   backend=backend, num_envs=num_envs, config=c)
    run_envs = len(range(0, num_trials, num_envs)) * num_envs  # every env of every batch ran
    results.append("primitives", "pick_place throughput", run_envs / max(secs, 1e-9),
                   "primitives/s", backend=backend, num_envs=num_envs, config=c)


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--backend", default="jax", choices=BACKENDS)
  p.add_argument("--num-envs", type=int, default=4)
  p.add_argument("--trials", type=int, default=8)
  p.add_argument("--types", default="", help="comma-separated object names (default: all kits "
                 "and blocks)")
  p.add_argument("--seed", type=int, default=0)
  a = p.parse_args()
  types = [t.strip() for t in a.types.split(",") if t.strip()] or default_types()
  run(a.backend, a.num_envs, a.trials, types, a.seed)


if __name__ == "__main__":
  main()
