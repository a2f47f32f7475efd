"""The per-env scene description shared by tasks, the world and the renderer.

A `Layout` fixes what one env holds: up to `MAX_OBJECTS` object slots (type, size, texture, spawn
pose, fixed or movable) plus the end effector. Tasks produce layouts (`sample`), the world turns a
layout into per-env model fields and an initial state (`World.reset`), and the renderer draws one.
Every field is an array with a static shape, so a batch of layouts is the same pytree with a leading
batch axis and one compiled program serves every combination of objects.

Conventions (fixed project-wide):
* Object slot `i` has segmentation id `SEG_FIRST_OBJECT + i` inside vimajax; the VIMA-Bench ids
  (5.. for suction, 4.. for spatula) are produced only by the VIMA-compatible API layer.
* `size` holds the object's full extents (x, y, z) in metres after any scaling: what collision,
  free-space sampling and rendering use. For kitting shapes this is the footprint of spec §3.3
  times the per-axis scaling (height scaling of task 06/08 changes size[2]).
* `pos` is the position of the object frame, which sits at the centre of the object's bounding box
  (so an object resting on the table has pos[2] = size[2] / 2). `yaw` is about world +z.
* Quaternions inside the simulator are MuJoCo (w, x, y, z); actions use VIMA's (x, y, z, w).
"""
from __future__ import annotations

import jax.numpy as jnp
from flax import struct

MAX_OBJECTS = 8  # the largest VIMA-Bench scene (sweeps with 3 targets) has 8 task objects
SUCTION, SPATULA = 0, 1

# Segmentation ids used inside vimajax (uint8 images).
SEG_PLANE = 0
SEG_TABLE = 1
SEG_ROBOT = 2  # only when the arm is shown; hidden in observations as in VIMA-Bench
SEG_FIRST_OBJECT = 3
SEG_EMPTY = 255


@struct.dataclass
class Layout:
  """One env's objects. Shapes below are for one env; batches add a leading axis."""

  obj_type: jnp.ndarray  # int32 [S] index into vimajax.assets.encyclopedia.OBJECTS
  size: jnp.ndarray  # float32 [S, 3] full extents in metres
  texture: jnp.ndarray  # int32 [S] index into vimajax.assets.encyclopedia.TEXTURES
  pos: jnp.ndarray  # float32 [S, 3] spawn position of the object frame (bbox centre)
  yaw: jnp.ndarray  # float32 [S] spawn yaw about +z
  fixed: jnp.ndarray  # bool [S] True: static base object (container, zone, line...)
  active: jnp.ndarray  # bool [S] slot in use
  ee: jnp.ndarray  # int32 [] SUCTION or SPATULA

  @classmethod
  def empty(cls, num_slots: int = MAX_OBJECTS) -> "Layout":
    s = num_slots
    return cls(
        obj_type=jnp.zeros((s,), jnp.int32),
        size=jnp.full((s, 3), 0.05, jnp.float32),
        texture=jnp.zeros((s,), jnp.int32),
        pos=jnp.zeros((s, 3), jnp.float32),
        yaw=jnp.zeros((s,), jnp.float32),
        fixed=jnp.zeros((s,), bool),
        active=jnp.zeros((s,), bool),
        ee=jnp.asarray(SUCTION, jnp.int32),
    )

  @property
  def num_slots(self) -> int:
    return self.obj_type.shape[-1]
