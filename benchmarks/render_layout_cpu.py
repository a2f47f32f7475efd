"""Scene-BVH layout of the hidden variant geoms, timed on the CPU with Warp's CPU kernels.

    MJX_WARP_ENABLED=true JAX_PLATFORMS=cpu .venv/bin/python -m benchmarks.render_layout_cpu \
        [--num-envs 16] [--reps 3] [--seed 0] [--variants plain,pt_body,...]

Envs: half `benchmarks.world` 8-object random layouts, half task-sampled scenes. Each variant is
the jitted ray cast (refit + RGB + seg, as `benchmarks.render_profile`), timed with
`benchmarks.timing.timed`; its frames are compared with the plain cast of the same states.
"""
from __future__ import annotations

import argparse
import copy
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.timing import timed

TASK_SAMPLE = ("visual_manipulation", "rearrange", "sweep_without_exceeding", "novel_noun",
               "scene_understanding", "manipulate_old_neighbor", "follow_order", "same_shape")


def task_layouts(n: int, seed: int = 0):
  """`n` task-sampled workspace layouts (round robin over TASK_SAMPLE that exist)."""
  from vimajax.tasks import TASKS
  from vimajax.sample_render import stack
  names = [t for t in TASK_SAMPLE if t in TASKS]
  out = []
  for i in range(n):
    t = TASKS[names[i % len(names)]]
    ep = jax.jit(t.sample, static_argnums=1)(jax.random.key(seed + i), t.default_config())
    out.append(ep.layout)
  return stack(out)


def scenes(num_envs: int, seed: int = 0):
  from benchmarks.world import layouts
  from vimajax.sample_render import stack
  a = layouts(num_envs - num_envs // 2, seed=seed)
  b = task_layouts(num_envs // 2, seed)
  return jax.tree.map(lambda x, y: jnp.concatenate([x, y]), a, b)


def main(num_envs: int, reps: int, variants: list[str] | None, seed: int = 0):
  from mujoco import mjx
  from benchmarks import render_profile as RP
  from vimajax import render as R
  from vimajax.world import World, WorldConfig
  w = World(WorldConfig(impl="warp", num_envs=num_envs))
  t = time.perf_counter()
  state = jax.block_until_ready(w.batch_reset(scenes(num_envs, seed)))
  print(f"reset {time.perf_counter() - t:.1f} s; nactive per env",
        np.asarray(state.layout.active).sum(-1))
  out = RP.layout_variants(w, state, num_envs, reps, variants)
  return out


if __name__ == "__main__":
  ap = argparse.ArgumentParser()
  ap.add_argument("--num-envs", type=int, default=16)
  ap.add_argument("--reps", type=int, default=3)
  ap.add_argument("--variants", default="", help="comma-separated names (default: all)")
  ap.add_argument("--seed", type=int, default=0)
  a = ap.parse_args()
  main(a.num_envs, a.reps, [v for v in a.variants.split(",") if v] or None, a.seed)
