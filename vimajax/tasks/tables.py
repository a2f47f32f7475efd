"""Per-object-type tables of the tasks (numpy constants; indexing with a traced type id gathers).

Sizes follow spec §3.1; footprints and collision boxes come from `vimajax.assets.shapes`.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from vimajax.assets import encyclopedia as enc
from vimajax.assets import shapes as _shapes
from vimajax.tasks.stream import as_stream


def _table(fn, dtype=np.float32) -> np.ndarray:
  return np.asarray([fn(o) for o in enc.OBJECTS], dtype)


EXTENT = _table(lambda o: o.extent)  # [T, 3] geometry extents at scaling 1
SIZE_LOW = _table(lambda o: o.size_low)  # [T, 3] §3.1 sampling range
SIZE_HIGH = _table(lambda o: o.size_high)
SYMMETRY = _table(lambda o: o.symmetry)  # [T]
PROFILE = _table(lambda o: o.profile, np.int32)  # [T]
MOVABLE = _table(lambda o: o.movable, bool)  # [T]
ORIGIN = _table(lambda o: o.origin)  # [T, 3] VIMA URDF origin in the bbox-centre frame
FOLLOWS_SAMPLE = _table(lambda o: o.size_follows_sample, bool)  # [T]
CONTAINER_RULE = _table(lambda o: o.kind == "container", bool)  # [T] height / 1.1
HOLLOW = _table(lambda o: o.name in ("frame", "square"), bool)  # [T] outline objects (§7.0)


def _variants():
  dark = np.arange(len(enc.TEXTURES), dtype=np.int32)
  light = dark.copy()
  for i, n in enumerate(enc.TEXTURE_NAMES):
    try:
      dark[i] = enc.texture_index(enc.dark_variant(n))
      light[i] = enc.texture_index(enc.light_variant(n))
    except ValueError:
      pass  # no pair (single textures, paisleys, olive, gray): its own variant
  return dark, light


DARK_OF, LIGHT_OF = _variants()  # [X] texture -> its dark / light variant


# Top-down footprints, rows (pos xyz, quat wxyz, half-size xyz) at scaling 1; half-size 0 = unused.
# The "hull" collision boxes of vimajax.assets.shapes (what the physics collides with, so every
# pick point grips), except the outline objects frame and square, whose visible bars ("parts")
# are what VIMA's rendered occupancy mask shows (their inside stays free, as in §1.7).
def _footprint_table() -> np.ndarray:
  t = _shapes.box_table("hull")
  parts = _shapes.box_table("parts")
  for i, o in enumerate(enc.OBJECTS):
    if o.kind in ("frame", "square"):
      t[i] = parts[i]
  return t


BOXES = _footprint_table()  # [T, MAX_BOXES, 10]
HULL_BOXES = _shapes.box_table("hull")  # [T, MAX_BOXES, 10] what the physics collides with


def sample_size(rs, obj_type) -> jnp.ndarray:
  """Uniform per-axis draw from the §3.1 range of `obj_type` (int []): float [3].

  `rs` is a Stream (preferred: compiles fast) or a PRNG key."""
  rs = as_stream(rs, 3)
  lo, hi = jnp.asarray(SIZE_LOW)[obj_type], jnp.asarray(SIZE_HIGH)[obj_type]
  return lo + (hi - lo) * rs.uniform((3,))


def geometry_size(obj_type, sampled, scaling=1.0) -> jnp.ndarray:
  """jnp twin of `encyclopedia.geometry_size`: the extents a `Layout.size` holds, float [3]."""
  sampled = jnp.asarray(sampled, jnp.float32)
  z_div = jnp.where(jnp.asarray(CONTAINER_RULE)[obj_type], 1.1, 1.0)
  templ = sampled.at[2].set(sampled[2] / z_div)
  base = jnp.where(jnp.asarray(FOLLOWS_SAMPLE)[obj_type], templ, jnp.asarray(EXTENT)[obj_type])
  return base * jnp.broadcast_to(jnp.asarray(scaling, jnp.float32), (3,))
