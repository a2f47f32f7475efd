"""Pick-place primitive: success rate, physics steps and throughput over random trials per object type.

    python -m benchmarks.primitives --backend jax --num-envs 4 --trials 8 --types "block,letter A"
    MJX_WARP_ENABLED=true python -m benchmarks.primitives --backend warp --num-envs 4 --trials 4
    python -m benchmarks.primitives --backend warp --num-envs 4096 --trials 1000 --max-seconds 170

Each trial: one movable object at a random pose (x in [0.3, 0.7], y in [-0.4, 0.4], any yaw),
picked at its centre with a random tool yaw and placed at a random pose. Success (issue 3): the
object ends within 1 cm and 5 degrees (modulo its symmetry; symmetry 0 ignores yaw) of the
commanded pose, and the primitive neither failed nor timed out. One compiled batch program
(`vimajax.primitives.batch_run`) serves every type: the type is data. Compilation and steady state
are timed separately. Rows go to benchmarks/results.csv after every type (success %, mean / max
physics steps, primitives/s, p99 errors), so a run stopped by --max-seconds keeps what it measured;
types it did not reach get no rows and are named on stdout.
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
POS_TOL, YAW_TOL = 0.01, np.deg2rad(5.0)


def default_types() -> list[str]:
  return [o.name for o in E.OBJECTS if o.movable and o.kind in ("kit", "box")]


def trials(key, type_id: int, n: int, num_slots: int):
  """n random (layout [n], action [n], target xy [n, 2], target yaw [n]) for one object type."""
  o = E.OBJECTS[type_id]
  k = jax.random.split(key, 6)
  lo, hi = jnp.array([0.3, -0.4]), jnp.array([0.7, 0.4])
  xy0 = jax.random.uniform(k[0], (n, 2), minval=lo, maxval=hi)
  xy1 = jax.random.uniform(k[1], (n, 2), minval=lo, maxval=hi)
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


def errors(pos, quat, xy1, yaw1, symmetry: float):
  """Position error [n] (m) and yaw error [n] (rad, folded by the symmetry; 0 when it is 0) of
  object poses pos [n, 3], quat [n, 4] (wxyz) against targets xy1 [n, 2], yaw1 [n]."""
  w, x, y, z = (quat[:, i] for i in range(4))
  yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
  err_pos = np.linalg.norm(pos[:, :2] - xy1, axis=-1)
  if symmetry <= 0:
    return err_pos, np.zeros_like(err_pos)
  d = np.mod(yaw - yaw1, symmetry)
  return err_pos, np.minimum(d, symmetry - d)


def run(backend: str, num_envs: int, num_trials: int, types: list[str], seed: int = 0,
        max_seconds: float = float("inf"), mode: str = "stream", refill_every: int = 8) -> dict:
  """Runs the trials; appends rows per type; returns {type: success fraction} for those run.

  mode "lockstep": batches of num_envs trials through `primitives.batch_run` (a batch costs its
  slowest env). "stream": all trials of a type (at least num_envs) through
  `primitive_stream.stream_run` with num_envs slots (a slot takes the next trial when its
  primitive ends); the same trials as lockstep (same keys per batch of num_envs). The first call
  of the compiled program is timed apart; in stream mode it runs the first type once more.
  `refill_every`: stream refill period in steps (see `vimajax.primitive_stream`)."""
  from vimajax import primitive_stream as PS
  if backend not in BACKENDS:
    raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
  if mode not in ("lockstep", "stream"):
    raise ValueError(f"unknown mode {mode!r}; valid: lockstep, stream")
  names = {o.name: i for i, o in enumerate(E.OBJECTS)}
  bad = [t for t in types if t not in names]
  if bad:
    raise ValueError(f"unknown object types {bad}; valid: {', '.join(default_types())}")
  t_begin = time.perf_counter()
  world = World(WorldConfig(impl=backend, num_envs=num_envs))
  poses = jax.jit(jax.vmap(world.object_poses))
  cfg = dict(trials=num_trials, seed=seed, max_steps=P.PrimitiveConfig().max_steps, mode=mode)
  if mode == "lockstep":
    prim = jax.jit(lambda s, a: P.batch_run(world, s, a, "pick_place"))
  else:
    every = refill_every
    cfg.update(refill_every=every, lanes=PS.default_lanes(num_envs, every))
    prim = jax.jit(lambda lay, a: PS.stream_run(world, lay, a, "pick_place", refill_every=every))
  row = lambda metric, value, unit, c=cfg: results.append(
      "primitives", metric, value, unit, backend=backend, num_envs=num_envs, config=c)
  compiled, warm, last_batch, steady_secs, steady_envs = None, False, 0.0, 0.0, 0
  out_rates, all_ok, all_steps = {}, [], []
  batch = lambda t, b: trials(jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), t),
                                                 b), t, num_envs, world.ix.num_slots)

  def call(args, what):
    """One timed call of the compiled program (compiled, and its first call timed apart)."""
    nonlocal compiled, warm, last_batch
    if compiled is None:
      t0 = time.perf_counter()
      compiled = prim.lower(*args).compile()
      row(f"compile pick_place {what}", time.perf_counter() - t0, "s")
    steady = warm
    for _ in range(1 if warm or mode == "lockstep" else 2):  # stream: a warm-up call first
      t0 = time.perf_counter()
      out = jax.block_until_ready(compiled(*args))
      last_batch = time.perf_counter() - t0
      if not warm:  # the very first call also loads kernels: timed apart, not in the throughput
        row(f"first pick_place {what}", last_batch, "s")
        warm = True
      else:
        steady = True
    return out, steady

  for name in types:
    t = names[name]
    sym = E.OBJECTS[t].symmetry
    ok_l, steps_l, ep_l, ey_l, secs, ran = [], [], [], [], 0.0, 0
    if mode == "lockstep":
      parts = range(0, num_trials, num_envs)
    else:  # all of the type's trials in one call: the lockstep batches, concatenated
      n_all = max(num_trials, num_envs)
      parts = [jax.tree.map(lambda *x: jnp.concatenate(x)[:n_all],
                            *[batch(t, b) for b in range(0, n_all, num_envs)])]
    for b in parts:
      if time.perf_counter() - t_begin + last_batch > max_seconds:
        break
      if mode == "lockstep":
        lay, act, xy1, yaw1 = batch(t, b)
        (out, info), steady = call((world.batch_reset(lay), act), "batch")
        pos, quat = jax.device_get(poses(out))
      else:
        lay, act, xy1, yaw1 = b
        ((pos, quat), info), steady = call((lay, act), "stream")
        pos, quat = jax.device_get((pos, quat))
      if steady:
        secs += last_batch
        ran += len(xy1)
      info = jax.device_get(info)
      ep, ey = errors(np.asarray(pos[:, 0]), np.asarray(quat[:, 0]), np.asarray(xy1),
                      np.asarray(yaw1), sym)
      ok = (ep < POS_TOL) & (ey < YAW_TOL) & ~np.asarray(info.failed)
      for i in np.flatnonzero(~ok)[:5]:  # what failed, to find it again (seed, type, batch, env)
        where = (b, i) if mode == "lockstep" else (i - i % num_envs, i % num_envs)
        print(f"[primitives] fail {name} batch {where[0]} env {where[1]}: {1000 * ep[i]:.1f} mm, "
              f"{np.degrees(ey[i]):.1f} deg, steps {int(info.steps[i])}, "
              f"failed {bool(info.failed[i])}, grasped {bool(info.grasped[i])}")
      ok_l.append(ok)
      steps_l.append(np.asarray(info.steps))
      ep_l.append(ep)
      ey_l.append(ey)
    if not ok_l:
      print(f"[primitives] {name}: not reached within --max-seconds {max_seconds}")
      continue
    n = min(num_trials, sum(len(o) for o in ok_l))
    ok, steps = np.concatenate(ok_l)[:n], np.concatenate(steps_l)[:n]
    ep, ey = np.concatenate(ep_l)[:n], np.concatenate(ey_l)[:n]
    c = dict(cfg, object=name, trials=n)
    row("pick_place success", 100.0 * ok.mean(), "%", c)
    row("pick_place mean steps", float(steps.mean()), "steps", c)
    row("pick_place max steps", float(steps.max()), "steps", c)
    row("pick_place p99 position error", 1000.0 * float(np.quantile(ep, 0.99)), "mm", c)
    row("pick_place p99 yaw error", float(np.degrees(np.quantile(ey, 0.99))), "deg", c)
    if ran:
      row("pick_place throughput", ran / max(secs, 1e-9), "primitives/s", c)
    out_rates[name] = float(ok.mean())
    all_ok.append(ok)
    all_steps.append(steps)
    steady_secs, steady_envs = steady_secs + secs, steady_envs + ran
  if all_ok:
    c = dict(cfg, objects=len(all_ok), trials=int(sum(len(o) for o in all_ok)))
    row("pick_place success (all types)", 100.0 * np.concatenate(all_ok).mean(), "%", c)
    row("pick_place max steps (all types)", float(np.concatenate(all_steps).max()), "steps", c)
    if steady_envs:
      row("pick_place throughput (all types)", steady_envs / max(steady_secs, 1e-9),
          "primitives/s", c)
  print(f"[primitives] wall {time.perf_counter() - t_begin:.1f} s")
  return out_rates


def main():
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--backend", default="jax", choices=BACKENDS)
  p.add_argument("--num-envs", type=int, default=4)
  p.add_argument("--trials", type=int, default=8, help="trials per object type")
  p.add_argument("--types", default="", help="comma-separated object names (default: all kits "
                 "and blocks)")
  p.add_argument("--seed", type=int, default=0)
  p.add_argument("--max-seconds", type=float, default=float("inf"),
                 help="wall budget: no batch starts that would end after it (est. from the last)")
  p.add_argument("--mode", default="stream", choices=("lockstep", "stream"),
                 help="lockstep: batches of --num-envs (batch_run); stream: each type's trials "
                 "through --num-envs slots (primitive_stream.stream_run; use trials >> num-envs)")
  p.add_argument("--refill-every", type=int, default=8, help="stream: refill period (steps)")
  a = p.parse_args()
  types = [t.strip() for t in a.types.split(",") if t.strip()] or default_types()
  run(a.backend, a.num_envs, a.trials, types, a.seed, a.max_seconds, a.mode, a.refill_every)


if __name__ == "__main__":
  main()
