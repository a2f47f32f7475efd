"""Renders a sample batch of varied envs (front + top, RGB + segmentation) to PNGs.

    python -m vimajax.sample_render [--out docs/images] [--num-envs 4] [--seed 0] [--settle 0]

Until episode generation exists this is the README's main job. `random_layout` is a simple
host-side sampler (random types, textures, non-overlapping poses in the workspace) that tests and
benchmarks reuse; the tasks' own samplers follow spec 1.7.
"""
from __future__ import annotations

import argparse
import os

from vimajax.headless import default_gl

default_gl()  # before mujoco is imported: egl, osmesa or off

import jax
import jax.numpy as jnp
import numpy as np

from vimajax import layout as L
from vimajax.assets import encyclopedia as E

WORKSPACE = ((0.25, 0.75), (-0.5, 0.5))


def random_layout(seed: int, num_objects: int = 6, num_slots: int = L.MAX_OBJECTS,
                  types: list[int] | None = None, textures: list[int] | None = None,
                  ee: int = L.SUCTION) -> L.Layout:
  """A layout of `num_objects` random objects at rest, non-overlapping, inside the workspace."""
  if not 0 <= num_objects <= num_slots:
    raise ValueError(f"num_objects must be in [0, {num_slots}], got {num_objects}")
  rng = np.random.default_rng(seed)
  pool = E.object_ids("D19") + E.object_ids("B6") if types is None else list(types)
  tex_pool = list(range(E.NUM_ENCYCLOPEDIA_TEXTURES)) if textures is None else list(textures)
  lay = jax.device_get(L.Layout.empty(num_slots))
  ot, size, tex = np.array(lay.obj_type), np.array(lay.size), np.array(lay.texture)
  pos, yaw = np.array(lay.pos), np.array(lay.yaw)
  fixed, active = np.array(lay.fixed), np.array(lay.active)
  placed = []  # (x, y, radius)
  for i in range(num_objects):
    for _ in range(200):
      t = int(rng.choice(pool))
      o = E.OBJECTS[t]
      ext = np.array(E.geometry_size(o.name, rng.uniform(o.size_low, o.size_high)))
      r = 0.5 * float(np.hypot(ext[0], ext[1]))
      x = rng.uniform(WORKSPACE[0][0] + r, WORKSPACE[0][1] - r)
      y = rng.uniform(WORKSPACE[1][0] + r, WORKSPACE[1][1] - r)
      if all(np.hypot(x - px, y - py) > r + pr + 0.005 for px, py, pr in placed):
        break
    else:
      break
    placed.append((x, y, r))
    ot[i], size[i], tex[i] = t, ext, int(rng.choice(tex_pool))
    pos[i], yaw[i] = (x, y, ext[2] / 2), rng.uniform(0, 2 * np.pi)
    fixed[i], active[i] = not o.movable, True
  return L.Layout(obj_type=jnp.asarray(ot), size=jnp.asarray(size, jnp.float32),
                  texture=jnp.asarray(tex), pos=jnp.asarray(pos, jnp.float32),
                  yaw=jnp.asarray(yaw, jnp.float32), fixed=jnp.asarray(fixed),
                  active=jnp.asarray(active), ee=jnp.asarray(ee, jnp.int32))


def stack(layouts: list[L.Layout]) -> L.Layout:
  return jax.tree.map(lambda *x: jnp.stack(x), *layouts)


def seg_to_rgb(seg: np.ndarray) -> np.ndarray:
  """Fixed palette for viewing segmentation ids (uint8 [H, W] -> [H, W, 3])."""
  pal = np.random.default_rng(7).integers(40, 255, (256, 3)).astype(np.uint8)
  pal[L.SEG_PLANE], pal[L.SEG_TABLE], pal[L.SEG_EMPTY] = (230, 230, 230), (60, 60, 60), (0, 0, 0)
  return pal[seg]


RENDERERS = ("cpu", "warp")


def main(out: str = "docs/images", num_envs: int = 4, seed: int = 0, settle: int = 0,
         renderer: str = "cpu") -> list[str]:
  """Renders `num_envs` random envs; returns the written paths. settle > 0 steps MJX first.
  renderer "cpu": MuJoCo's OpenGL renderer on the MJX-JAX world; "warp": MJX-Warp physics and its
  batch renderer (file names get a `_warp` suffix)."""
  from PIL import Image
  from vimajax.render import CpuRenderer, WarpRenderer
  from vimajax.world import World, WorldConfig
  if renderer not in RENDERERS:
    raise ValueError(f"unknown renderer {renderer!r}; valid: {', '.join(RENDERERS)}")
  world = World(WorldConfig(impl="jax" if renderer == "cpu" else "warp", num_envs=num_envs))
  lays = stack([random_layout(seed * 1000 + i, num_objects=4 + i % 5) for i in range(num_envs)])
  target = lays
  if settle > 0 or renderer == "warp":
    target = world.batch_reset(lays)
  if settle > 0:
    target = world.batch_step(target, target.data.ctrl, settle)
  if renderer == "warp":
    wr = WarpRenderer(world, num_envs)  # keep it alive until the frames are back: its render
    obs = jax.device_get(jax.jit(wr.render)(target))  # context's buffers go with it
  else:
    with CpuRenderer(world) as r:
      obs = r.render(target)
  suffix = "" if renderer == "cpu" else "_" + renderer
  os.makedirs(out, exist_ok=True)
  paths = []
  for i in range(num_envs):
    for cam in ("front", "top"):
      img = np.concatenate([obs["rgb"][cam][i], seg_to_rgb(obs["segm"][cam][i])], axis=0)
      p = os.path.join(out, f"world_env{i}_{cam}{suffix}.png")
      Image.fromarray(img).save(p)
      paths.append(p)
  return paths


if __name__ == "__main__":
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--out", default="docs/images")
  ap.add_argument("--num-envs", type=int, default=4)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--settle", type=int, default=0, help="MJX physics steps before rendering")
  ap.add_argument("--renderer", default="cpu", choices=RENDERERS)
  a = ap.parse_args()
  for p in main(a.out, a.num_envs, a.seed, a.settle, a.renderer):
    print(p)
