"""Pick-place primitive: success rate, physics steps and throughput over random trials per object type.

    python -m benchmarks.primitives --backend jax --num-envs 4 --trials 8 --types "block,letter A"
    MJX_WARP_ENABLED=true python -m benchmarks.primitives --backend warp --num-envs 4 --trials 4
    python -m benchmarks.primitives --backend warp --num-envs 4096 --trials 1000           # GPU
    ... --mode lockstep --max-seconds 170    # batches of num-envs, each costs its slowest env

Each trial: one movable object at a random pose (x in [0.3, 0.7], y in [-0.4, 0.4], any yaw),
picked at its centre with a random tool yaw and placed at a random pose. Success (issue 3): the
object ends within 1 cm and 5 degrees (modulo its symmetry; symmetry 0 ignores yaw) of the
commanded pose, and the primitive neither failed nor timed out. One compiled program serves every
type: the type is data. Default mode "stream": every type's trials, mixed, through
`vimajax.primitive_stream.stream_run` (continuous batching over --num-envs slots); "lockstep":
batches through `vimajax.primitives.batch_run`. Compilation, the first call and steady state are
timed apart. Rows go to benchmarks/results.csv (per type: success %, mean / max physics steps,
p99 errors; all types: success, max steps, primitives/s); in lockstep mode after every type, so a
run stopped by --max-seconds keeps what it measured.
"""
from __future__ import annotations

import argparse
import functools
import time

_T_IMPORT = time.perf_counter()  # the setup print counts from here (imports included)

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import results
from vimajax import layout as L
from vimajax import primitives as P
from vimajax.assets import encyclopedia as E
from vimajax.world import GRAPH_MODES, World, WorldConfig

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


def _report(row, cfg, name, ok, steps, ep, ey, throughput=None) -> None:
  """Rows of one object type (or all types: name None)."""
  c = dict(cfg, object=name, trials=len(ok)) if name else dict(cfg, trials=len(ok))
  tag = "" if name else " (all types)"
  row(f"pick_place success{tag}", 100.0 * ok.mean(), "%", c)
  if name:
    row("pick_place mean steps", float(steps.mean()), "steps", c)
  row(f"pick_place max steps{tag}", float(steps.max()), "steps", c)
  row(f"pick_place p99 steps{tag}", float(np.quantile(steps, 0.99)), "steps", c)
  row(f"pick_place share over 200 steps{tag}", 100.0 * float((steps > 200).mean()), "%", c)
  # With max_steps <= 200 no trial can exceed 200: the ones cut at the bound show here.
  row(f"pick_place share at the step bound{tag}", 100.0 * float((steps >= cfg["max_steps"]).mean()),
      "%", c)
  if name:
    row("pick_place p99 position error", 1000.0 * float(np.quantile(ep, 0.99)), "mm", c)
    row("pick_place p99 yaw error", float(np.degrees(np.quantile(ey, 0.99))), "deg", c)
  if throughput:
    row(f"pick_place throughput{tag}", throughput, "primitives/s", c)


def _outcome(name, pos, quat, info, xy1, yaw1, batch_of):
  """ok, steps, position / yaw errors of one type's trials; prints up to 5 failures."""
  ep, ey = errors(np.asarray(pos[:, 0]), np.asarray(quat[:, 0]), np.asarray(xy1),
                  np.asarray(yaw1), E.OBJECTS[[o.name for o in E.OBJECTS].index(name)].symmetry)
  ok = (ep < POS_TOL) & (ey < YAW_TOL) & ~np.asarray(info.failed)
  for i in np.flatnonzero(~ok)[:5]:  # what failed, to find it again (seed, type, batch, env)
    b, e = batch_of(i)
    print(f"[primitives] fail {name} batch {b} env {e}: {1000 * ep[i]:.1f} mm, "
          f"{np.degrees(ey[i]):.1f} deg, steps {int(info.steps[i])}, "
          f"failed {bool(info.failed[i])}, grasped {bool(info.grasped[i])}")
  return ok, np.asarray(info.steps), ep, ey


def run(backend: str, num_envs: int, num_trials: int, types: list[str], seed: int = 0,
        max_seconds: float = float("inf"), mode: str = "stream", refill_every: int = 8,
        graph_mode: str = "auto", lanes: int | None = None, rounds: bool = False) -> dict:
  """Runs the trials; appends rows; returns {type: success fraction} for the types run.

  The trials of type t are batches b = 0, num_envs, ... of `trials(fold_in(fold_in(key(seed), t),
  b))`, cut to num_trials, in both modes. mode "lockstep": each batch of num_envs trials through
  `primitives.batch_run` (a batch costs its slowest env); rows after every type, and no batch starts
  past --max-seconds. "stream": the trials of ALL types, in a fixed shuffled order, through
  `primitive_stream.stream_run` with num_envs slots (a slot takes the next trial when its
  primitive ends): one compiled call, run twice (the first timed apart as the warm-up); the
  throughput is for the mixed stream (rows "(all types)"); when a second call would end past
  --max-seconds, the warm-up call's outputs and time are the measurement (config timed_call
  "first"). `refill_every` / `lanes`: stream refill period and width (lanes None:
  `primitive_stream.default_lanes`; num_envs resets every slot at each refill, as one batch the
  size of the world); `rounds`: stream_run's refill without a cond (refill_every ticks, then a
  refill). `graph_mode`: WorldConfig.graph_mode (who captures the Warp kernels' CUDA
  graphs)."""
  if backend not in BACKENDS:
    raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
  if mode not in ("lockstep", "stream"):
    raise ValueError(f"unknown mode {mode!r}; valid: lockstep, stream")
  names = {o.name: i for i, o in enumerate(E.OBJECTS)}
  bad = [t for t in types if t not in names]
  if bad:
    raise ValueError(f"unknown object types {bad}; valid: {', '.join(default_types())}")
  t_begin = time.perf_counter()
  world = World(WorldConfig(impl=backend, num_envs=num_envs, graph_mode=graph_mode))
  print(f"[primitives] setup: imports to World built {time.perf_counter() - _T_IMPORT:.1f} s")
  cfg = dict(trials=num_trials, seed=seed, max_steps=P.PrimitiveConfig().max_steps, mode=mode,
             graph_mode=graph_mode)
  row = lambda metric, value, unit, c: results.append(
      "primitives", metric, value, unit, backend=backend, num_envs=num_envs, config=c)
  batch = lambda t, b: trials(jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), t),
                                                 b), t, num_envs, world.ix.num_slots)
  runner = _lockstep if mode == "lockstep" else functools.partial(_stream, lanes=lanes, rounds=rounds)
  rates = runner(world, cfg, row, batch, names, types, num_envs, num_trials, t_begin, max_seconds,
                 refill_every)
  print(f"[primitives] wall {time.perf_counter() - t_begin:.1f} s")
  return rates


def _timed_call(compiled, args):
  t0 = time.perf_counter()
  out = jax.block_until_ready(compiled(*args))
  return out, time.perf_counter() - t0


def _lockstep(world, cfg, row, batch, names, types, num_envs, num_trials, t_begin, max_seconds,
              _refill_every):
  prim = jax.jit(lambda s, a: P.batch_run(world, s, a, "pick_place"))
  poses = jax.jit(jax.vmap(world.object_poses))
  compiled, last, rates, all_ok, all_steps, secs, ran = None, 0.0, {}, [], [], 0.0, 0
  for name in types:
    t, parts = names[name], []
    for b in range(0, num_trials, num_envs):
      if time.perf_counter() - t_begin + last > max_seconds:
        break
      t0 = time.perf_counter()
      lay, act, xy1, yaw1 = batch(t, b)
      args = jax.block_until_ready((world.batch_reset(lay), act))
      if compiled is None:
        print(f"[primitives] setup: first trials + batch_reset {time.perf_counter() - t0:.1f} s")
        t0 = time.perf_counter()
        compiled = prim.lower(*args).compile()
        row("compile pick_place batch", time.perf_counter() - t0, "s", cfg)
        _, first = _timed_call(compiled, args)  # also loads kernels: timed apart
        row("first pick_place batch", first, "s", cfg)
      (out, info), last = _timed_call(compiled, args)
      secs, ran = secs + last, ran + len(xy1)
      pos, quat = jax.device_get(poses(out))
      parts.append(_outcome(name, pos, quat, jax.device_get(info), xy1, yaw1,
                            lambda i, b=b: (b, i)))
    if not parts:
      print(f"[primitives] {name}: not reached within --max-seconds {max_seconds}")
      continue
    ok, steps, ep, ey = (np.concatenate(x)[:num_trials] for x in zip(*parts))
    _report(row, cfg, name, ok, steps, ep, ey)
    rates[name] = float(ok.mean())
    all_ok.append(ok)
    all_steps.append(steps)
  if all_ok:
    c = dict(cfg, objects=len(all_ok))
    _report(row, c, None, np.concatenate(all_ok), np.concatenate(all_steps), None, None,
            ran / max(secs, 1e-9) if ran else None)
  return rates


def _stream(world, cfg, row, batch, names, types, num_envs, num_trials, t_begin, max_seconds,
            refill_every, lanes=None, rounds=False):
  from vimajax import primitive_stream as PS
  t_sample = time.perf_counter()
  cat = lambda parts: jax.tree.map(lambda *x: jnp.concatenate(x), *parts)
  per_type = [cat([batch(names[n], b) for b in range(0, num_trials, num_envs)]) for n in types]
  per_type = [jax.tree.map(lambda x: x[:num_trials], p) for p in per_type]
  lay, act, xy1, yaw1 = cat(per_type)
  total = len(xy1)
  if total < num_envs:
    raise ValueError(f"stream mode needs at least --num-envs trials in all ({total} < "
                     f"{num_envs}): raise --trials or add --types")
  order = np.random.default_rng(cfg["seed"]).permutation(total)  # mix the types in the stream
  lay, act = jax.tree.map(lambda x: x[order], (lay, act))
  lanes = PS.default_lanes(num_envs, refill_every) if lanes is None else lanes
  cfg = dict(cfg, refill_every=refill_every, lanes=lanes, objects=len(types))
  if rounds:
    cfg["rounds"] = True
  prim = jax.jit(lambda la, a: PS.stream_run(world, la, a, "pick_place", refill_every=refill_every,
                                             lanes=lanes, rounds=rounds))
  print(f"[primitives] setup: trials sampled {time.perf_counter() - t_sample:.1f} s")
  t0 = time.perf_counter()
  compiled = prim.lower(lay, act).compile()
  row("compile pick_place stream", time.perf_counter() - t0, "s", cfg)
  out, first = _timed_call(compiled, (lay, act))
  row("first pick_place stream", first, "s", cfg)
  print(f"[primitives] first stream call: {first:.1f} s for {total} trials")
  if time.perf_counter() - t_begin + first > max_seconds:
    (((pos, quat), info), secs), cfg = (out, first), dict(cfg, timed_call="first")
  else:
    ((pos, quat), info), secs = _timed_call(compiled, (lay, act))
  back = np.argsort(order)  # stream order -> trial order (types in blocks of num_trials)
  pos, quat, info = jax.tree.map(lambda x: np.asarray(x)[back], jax.device_get((pos, quat, info)))
  rates, all_ok, all_steps = {}, [], []
  for j, name in enumerate(types):
    sl = slice(j * num_trials, (j + 1) * num_trials)
    ok, steps, ep, ey = _outcome(name, pos[sl], quat[sl], jax.tree.map(lambda x: x[sl], info),
                                 xy1[sl], yaw1[sl], lambda i: divmod(i, num_envs))
    _report(row, cfg, name, ok, steps, ep, ey)
    rates[name] = float(ok.mean())
    all_ok.append(ok)
    all_steps.append(steps)
  _report(row, cfg, None, np.concatenate(all_ok), np.concatenate(all_steps), None, None,
          total / max(secs, 1e-9))
  return rates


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
                 help="lockstep: batches of --num-envs (batch_run); stream: all types' trials, mixed, "
                 "through --num-envs slots (primitive_stream.stream_run)")
  p.add_argument("--refill-every", type=int, default=8, help="stream: refill period (steps)")
  p.add_argument("--lanes", type=int, default=None,
                 help="stream: slots reset per refill (default: primitive_stream.default_lanes; "
                      "= --num-envs resets them all as one world-sized batch)")
  p.add_argument("--rounds", action="store_true",
                 help="stream: refill after every --refill-every ticks, without a cond")
  p.add_argument("--graph-mode", default="auto", choices=GRAPH_MODES,
                 help="MJX-Warp CUDA graph capture (WorldConfig.graph_mode)")
  a = p.parse_args()
  types = [t.strip() for t in a.types.split(",") if t.strip()] or default_types()
  run(a.backend, a.num_envs, a.trials, types, a.seed, a.max_seconds, a.mode, a.refill_every,
      a.graph_mode, a.lanes, a.rounds)


if __name__ == "__main__":
  main()
