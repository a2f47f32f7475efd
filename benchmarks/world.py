"""World throughput: physics env-steps/s and render frames/s vs num-envs (8-object VIMA scenes).

    python -m benchmarks.world --backend jax --num-envs 4 --render cpu        # CPU, tiny
    python -m benchmarks.world --backend warp --num-envs 256,1024,4096,16384 --render warp  # GPU

One frame = front + top, RGB + segmentation, 128 x 256. Compilation and steady state are timed
separately (after a warm-up call); each figure is appended to benchmarks/results.csv.
`--render-profile` adds where the render time goes (BVH refit, ray cast variants, unpacking).
"""
from __future__ import annotations

import argparse

from vimajax.headless import default_gl

default_gl()  # before mujoco is imported: egl, osmesa or off

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import results
from benchmarks.render_profile import profile_render
from benchmarks.timing import timed
from vimajax import layout as L
from vimajax.sample_render import random_layout, stack
from vimajax.world import World, WorldConfig

BACKENDS = ("jax", "warp")
RENDERERS = ("none", "cpu", "warp")
NUM_DISTINCT = 32  # distinct random layouts, tiled over the batch


def layouts(num_envs: int, num_objects: int = 8, seed: int = 0) -> L.Layout:
  base = [random_layout(seed + i, num_objects=num_objects,
                        ee=L.SPATULA if i % 8 == 7 else L.SUCTION)
          for i in range(min(num_envs, NUM_DISTINCT))]
  base = stack(base)
  idx = np.arange(num_envs) % base.obj_type.shape[0]
  return jax.tree.map(lambda x: x[idx], base)


def bench_physics(world: World, num_envs: int, nstep: int, reps: int, cfg: dict) -> World:
  lays = layouts(num_envs)
  state, t_reset, _ = timed(world.batch_reset, lays, reps=0)
  step = lambda s: world.batch_step(s, s.data.ctrl, nstep)
  state, t_compile, dt = timed(step, state, reps=reps)
  b = world.config.impl
  results.append("world", "physics_compile_s", t_compile, "s", backend=b, num_envs=num_envs,
                 config=cfg)
  results.append("world", "reset_compile_s", t_reset, "s", backend=b, num_envs=num_envs, config=cfg)
  results.append("world", "physics_env_steps_per_s", num_envs * nstep / dt, "env-steps/s",
                 backend=b, num_envs=num_envs, config=cfg)
  if np.isnan(np.asarray(state.data.qpos)).any():
    print("WARNING: NaN in qpos")
  return state


def bench_render(world: World, state, renderer: str, num_envs: int, reps: int, cfg: dict):
  from vimajax import render as R
  if renderer == "cpu":
    with R.CpuRenderer(world) as r:
      _, t_first, dt = timed(r.render, state, reps=max(1, reps // 4))
  else:
    wr = R.WarpRenderer(world, num_envs)
    fn = jax.jit(wr.render)
    _, t_first, dt = timed(fn, state, reps=reps)
  results.append("world", "render_first_call_s", t_first, "s", backend=renderer,
                 num_envs=num_envs, config=cfg)
  results.append("world", "render_frames_per_s", num_envs / dt, "frames/s", backend=renderer,
                 num_envs=num_envs, config=cfg)


def main(backend: str, num_envs: list[int], nstep: int, reps: int, renderer: str, slots: int,
         max_contact_points: int, max_geom_pairs: int, render_profile: bool = False):
  if backend not in BACKENDS:
    raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
  if renderer not in RENDERERS:
    raise ValueError(f"unknown renderer {renderer!r}; valid: {', '.join(RENDERERS)}")
  for n in num_envs:
    config = WorldConfig(impl=backend, num_slots=slots, num_envs=n,
                         max_contact_points=max_contact_points, max_geom_pairs=max_geom_pairs)
    cfg = dict(slots=slots, objects=8, nstep=nstep, reps=reps, renderer=renderer,
               max_contact_points=max_contact_points, max_geom_pairs=max_geom_pairs)
    world = World(config)
    state = bench_physics(world, n, nstep, reps, cfg)
    if renderer != "none":
      bench_render(world, state, renderer, n, reps, cfg)
    if render_profile and renderer == "warp":
      profile_render(world, state, n, reps, cfg)


if __name__ == "__main__":
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--backend", default="jax", help="|".join(BACKENDS))
  ap.add_argument("--num-envs", default="4", help="comma-separated batch sizes")
  ap.add_argument("--nstep", type=int, default=10, help="physics steps per compiled call")
  ap.add_argument("--reps", type=int, default=5)
  ap.add_argument("--render", default="cpu", help="|".join(RENDERERS))
  ap.add_argument("--slots", type=int, default=L.MAX_OBJECTS)
  ap.add_argument("--max-contact-points", type=int, default=64)
  ap.add_argument("--max-geom-pairs", type=int, default=48)
  ap.add_argument("--render-profile", action="store_true",
                  help="with --render warp: also time refit / cast / unpack variants")
  a = ap.parse_args()
  main(a.backend, [int(x) for x in a.num_envs.split(",")], a.nstep, a.reps, a.render, a.slots,
       a.max_contact_points, a.max_geom_pairs, a.render_profile)
