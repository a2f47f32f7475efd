"""The free-space spawn sampler of spec §1.7 in JAX, and a scene builder for task sampling.

The 320 x 160 top-down grid (rows along y, columns along x, cell (u, v) at x = 0.25 + v·0.003125,
y = -0.5 + u·0.003125) is occupied by every active object's footprint (the hull boxes of
`vimajax.assets.shapes`) and by the 1-cell border. The free mask is eroded by a k x k square,
k = round(D / 0.003125) with D the diagonal of the sampled footprint (k is traced, so one program
serves every object). `num_candidates` uniform proposals are drawn, and taking the first that passes
the erosion and the caller's extra rule (hollow objects, keep-apart) is a uniform draw from the
cells passing every
rule: the fixed-iteration equivalent of VIMA's retry loop. Yaw is uniform in [0, 2π).
Sampling never rasterises: `sample_free` proposes uniform cells whose window avoids the border and
tests each window square against the footprint boxes (separating axes), which is the continuous
form of the eroded mask (`occupancy` + `erode_free` are kept for tests and debugging).

Randomness: every function takes `rs`, a `base.Stream` (one threefry draw per sampling call; fast
to compile) or a plain PRNG key (a fresh stream each call; works, compiles slower).

The sampled size (§3.1 range x scaling) drives D and the keep-apart rules as in VIMA; the spawn
height is half the *geometry* height, so objects start resting on the table (VIMA spawns them at
half the sampled height, hovering up to ~2 cm; §1.7).
"""
from __future__ import annotations

from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vimajax.layout import Layout, MAX_OBJECTS, SUCTION
from vimajax.tasks import base

PIX = 0.003125
ROWS, COLS = 320, 160  # rows along y, columns along x (§1.2)
NUM_CANDIDATES = 128
_U, _V = np.meshgrid(np.arange(ROWS), np.arange(COLS), indexing="ij")
CELL_XY = np.stack([0.25 + _V * PIX, -0.5 + _U * PIX], -1).astype(np.float32)  # [ROWS, COLS, 2]
_BORDER = np.zeros((ROWS, COLS), bool)
_BORDER[0, :] = _BORDER[-1, :] = _BORDER[:, 0] = _BORDER[:, -1] = True


@struct.dataclass
class Scene:
  """A layout under construction, plus the §3.1 sampled sizes and the running `ok` flag."""

  obj_type: jnp.ndarray  # int32 [S]
  sample_size: jnp.ndarray  # float32 [S, 3] sampled size x scaling
  size: jnp.ndarray  # float32 [S, 3] geometry extents (Layout.size)
  texture: jnp.ndarray  # int32 [S]
  pos: jnp.ndarray  # float32 [S, 3] bbox-centre position
  yaw: jnp.ndarray  # float32 [S]
  fixed: jnp.ndarray  # bool [S]
  active: jnp.ndarray  # bool [S]
  ee: jnp.ndarray  # int32 []
  ok: jnp.ndarray  # bool [] every placement so far succeeded

  def layout(self) -> Layout:
    return Layout(obj_type=self.obj_type, size=self.size, texture=self.texture, pos=self.pos,
                  yaw=self.yaw, fixed=self.fixed, active=self.active, ee=self.ee)

  def ref_xy(self) -> jnp.ndarray:
    """VIMA reference points [S, 2] (base.ref_xy)."""
    return base.ref_xy(self.obj_type, self.pos, self.yaw)


def empty_scene(num_slots: int = MAX_OBJECTS, ee: int = SUCTION) -> Scene:
  s = num_slots
  return Scene(obj_type=jnp.zeros((s,), jnp.int32), sample_size=jnp.full((s, 3), 0.05, jnp.float32),
               size=jnp.full((s, 3), 0.05, jnp.float32), texture=jnp.zeros((s,), jnp.int32),
               pos=jnp.zeros((s, 3), jnp.float32), yaw=jnp.zeros((s,), jnp.float32),
               fixed=jnp.zeros((s,), bool), active=jnp.zeros((s,), bool),
               ee=jnp.asarray(ee, jnp.int32), ok=jnp.asarray(True))


def occupancy(scene: Scene) -> jnp.ndarray:
  """bool [ROWS, COLS]: cells covered by an active object's footprint."""
  cells = jnp.asarray(CELL_XY)

  def one(t, size, pos, yaw, active):
    return base.footprint_contains(t, size, pos, yaw, cells) & active

  occ = jax.vmap(one)(scene.obj_type, scene.size, scene.pos, scene.yaw, scene.active)
  return jnp.any(occ, 0)


def erode_free(occ, k) -> jnp.ndarray:
  """bool [ROWS, COLS]: cells whose k x k window (anchor k // 2, as cv2.erode) is free.

  Cells beyond the grid count as free (cv2's erosion border); the grid border itself is occupied.
  """
  # The barrier keeps XLA from constant-folding the integral image of an empty scene (slow).
  blocked = jax.lax.optimization_barrier((occ | jnp.asarray(_BORDER)).astype(jnp.int32))
  integ = jnp.pad(jnp.cumsum(jnp.cumsum(blocked, 0), 1), ((1, 0), (1, 0)))
  k = jnp.maximum(jnp.asarray(k, jnp.int32), 1)
  a = k // 2
  u = jnp.arange(ROWS)[:, None]
  v = jnp.arange(COLS)[None, :]
  r0, r1 = jnp.clip(u - a, 0, ROWS), jnp.clip(u - a + k, 0, ROWS)
  c0, c1 = jnp.clip(v - a, 0, COLS), jnp.clip(v - a + k, 0, COLS)
  count = integ[r1, c1] - integ[r0, c1] - integ[r1, c0] + integ[r0, c0]
  return count == 0


def window_blocked(scene: Scene, cell_uv, k) -> jnp.ndarray:
  """Whether the k x k window (anchor k // 2) of cells `cell_uv` (int [K, 2], (u, v)) meets an
  active object's footprint: bool [K]. The continuous equivalent of the eroded grid mask
  (separating-axis test of each window square against each footprint box); it agrees with
  `erode_free(occupancy(scene), k)` up to cells the boxes only graze."""
  a = k // 2
  lo = jnp.stack([-0.5 + (cell_uv[:, 0] - a) * PIX, 0.25 + (cell_uv[:, 1] - a) * PIX], -1)  # (y, x)
  lo = lo[:, ::-1]  # (x, y)
  half = (k - 1) * PIX / 2
  q = lo + half  # window centres [K, 2]

  def boxes(t, size, pos, yaw, active):
    c, h, by = base.footprint_boxes(t, size)
    return pos[:2] + base.rot2(yaw, c), h, yaw + by, active & jnp.all(h > 0, -1)

  c, h, th, use = jax.vmap(boxes)(scene.obj_type, scene.size, scene.pos, scene.yaw, scene.active)
  c, h, th, use = c.reshape(-1, 2), h.reshape(-1, 2), th.reshape(-1), use.reshape(-1)  # [N]
  cs, sn = jnp.abs(jnp.cos(th)), jnp.abs(jnp.sin(th))
  d = c[None, :, :] - q[:, None, :]  # [K, N, 2]
  ux = jnp.stack([jnp.cos(th), jnp.sin(th)], -1)
  uy = jnp.stack([-jnp.sin(th), jnp.cos(th)], -1)
  sep_x = jnp.abs(d[..., 0]) > cs * h[:, 0] + sn * h[:, 1] + half
  sep_y = jnp.abs(d[..., 1]) > sn * h[:, 0] + cs * h[:, 1] + half
  sep_u = jnp.abs(jnp.sum(d * ux, -1)) > h[:, 0] + half * (cs + sn)
  sep_v = jnp.abs(jnp.sum(d * uy, -1)) > h[:, 1] + half * (cs + sn)
  hit = ~(sep_x | sep_y | sep_u | sep_v) & use[None, :]
  return jnp.any(hit, -1)


def sample_free(rs: base.Stream, scene: Scene, diag, candidate_ok: Optional[Callable] = None,
                num_candidates: int = NUM_CANDIDATES):
  """A uniform free pose for a footprint of diagonal `diag` (§1.7).

  Candidates are uniform cells whose k x k window stays off the grid border; the first one whose
  window is clear of every footprint and that passes `candidate_ok` (xy [K, 2] -> bool [K]) wins,
  which is a uniform draw from the eroded free mask. Returns (xy [2], yaw [], ok []).
  """
  rs = base.as_stream(rs, 2 * num_candidates + 1)
  k = jnp.maximum(jnp.round(diag / PIX).astype(jnp.int32), 1)
  a = k // 2
  # Window rows [u - a, u - a + k - 1] must avoid the border rows 0 and ROWS - 1.
  u = rs.randint((num_candidates,), 1 + a, ROWS - 1 - (k - 1 - a))
  v = rs.randint((num_candidates,), 1 + a, COLS - 1 - (k - 1 - a))
  uv = jnp.stack([u, v], -1)
  fits = (ROWS - 2 >= k) & (COLS - 2 >= k)
  valid = ~window_blocked(scene, uv, k) & fits
  xy = jnp.stack([0.25 + v * PIX, -0.5 + u * PIX], -1).astype(jnp.float32)
  if candidate_ok is not None:
    valid = valid & candidate_ok(xy)
  first = jnp.argmax(valid)
  yaw = rs.uniform((), 0.0, 2 * jnp.pi)
  return xy[first], yaw, jnp.any(valid)


def spawn_diag(obj_type, sampled, scaling=1.0) -> jnp.ndarray:
  """The erosion diagonal D: the sampled footprint's diagonal (§1.7), or twice the collision
  radius when that is larger (only the pan, whose mesh exceeds its size range), so spawned objects
  never interpenetrate. (Visual-only parts, like the square's outline bars, may overlap as in VIMA.)"""
  sc = jnp.broadcast_to(jnp.asarray(scaling, jnp.float32), (3,))
  ssize = jnp.asarray(sampled, jnp.float32) * sc
  geo = base.geometry_size(obj_type, sampled, sc)
  return jnp.maximum(jnp.linalg.norm(ssize[:2]), 2.0 * base.collision_radius(obj_type, geo))


def put(scene: Scene, slot: int, obj_type, sampled, texture, fixed, xy, yaw, *, scaling=1.0,
        active=True, z=None) -> Scene:
  """Set slot `slot` (static int) to an object at an explicit pose (z defaults to resting)."""
  size = base.geometry_size(obj_type, sampled, scaling)
  ssize = jnp.asarray(sampled, jnp.float32) * jnp.broadcast_to(
      jnp.asarray(scaling, jnp.float32), (3,))
  zz = size[2] / 2 if z is None else z
  pos = jnp.concatenate([jnp.asarray(xy, jnp.float32)[:2], jnp.reshape(zz, (1,))])
  return scene.replace(
      obj_type=scene.obj_type.at[slot].set(obj_type),
      sample_size=scene.sample_size.at[slot].set(ssize),
      size=scene.size.at[slot].set(size), texture=scene.texture.at[slot].set(texture),
      pos=scene.pos.at[slot].set(pos), yaw=scene.yaw.at[slot].set(yaw),
      fixed=scene.fixed.at[slot].set(fixed), active=scene.active.at[slot].set(active))


def place(rs: base.Stream, scene: Scene, slot: int, obj_type, sampled, texture, fixed, *,
          scaling=1.0, active=True, candidate_ok: Optional[Callable] = None) -> Scene:
  """Put an object at a random free pose; `ok` turns False when no pose passes (if active)."""
  ssize = jnp.asarray(sampled, jnp.float32) * jnp.broadcast_to(
      jnp.asarray(scaling, jnp.float32), (3,))
  xy, yaw, ok = sample_free(rs, scene, spawn_diag(obj_type, sampled, scaling), candidate_ok)
  scene = put(scene, slot, obj_type, sampled, texture, fixed, xy, yaw, scaling=scaling,
              active=active)
  return scene.replace(ok=scene.ok & (ok | ~jnp.asarray(active)))


def move(rs: base.Stream, scene: Scene, slot: int,
         candidate_ok: Optional[Callable] = None) -> Scene:
  """Move an existing object to a random free pose; the occupancy still shows it where it is."""
  diag = jnp.maximum(jnp.linalg.norm(scene.sample_size[slot, :2]),
                     2.0 * base.collision_radius(scene.obj_type[slot], scene.size[slot]))
  xy, yaw, ok = sample_free(rs, scene, diag, candidate_ok)
  pos = scene.pos[slot].at[:2].set(xy)
  active = scene.active[slot]
  return scene.replace(pos=scene.pos.at[slot].set(jnp.where(active, pos, scene.pos[slot])),
                       yaw=scene.yaw.at[slot].set(jnp.where(active, yaw, scene.yaw[slot])),
                       ok=scene.ok & (ok | ~active))


def apart_ok(cand_xy, cand_size, other_xy, other_size, mask) -> jnp.ndarray:
  """§7.0 hollow / keep-apart rule: bool [K], False when a candidate centre is within
  max((a_x + b_x)/2, (a_y + b_y)/2) + 0.01 of a masked other centre.

  cand_xy [K, 2], cand_size [3] (sampled), other_xy [N, 2], other_size [N, 3], mask [N].
  """
  thr = jnp.maximum((cand_size[0] + other_size[:, 0]) / 2, (cand_size[1] + other_size[:, 1]) / 2)
  d = jnp.linalg.norm(cand_xy[:, None, :] - other_xy[None, :, :], axis=-1)  # [K, N]
  return ~jnp.any((d <= thr + 0.01) & mask[None, :], axis=-1)


def hollow_rule(scene: Scene, cand_size, mask=None) -> Callable:
  """candidate_ok keeping a candidate out of the active frames/squares of `scene` (or `mask`)."""
  hollow = scene.active & jnp.asarray(base.HOLLOW)[scene.obj_type]
  if mask is not None:
    hollow = hollow & mask
  ref = scene.ref_xy()
  ssize = jnp.asarray(cand_size, jnp.float32)
  return lambda xy: apart_ok(xy, ssize, ref, scene.sample_size, hollow)


def both(*rules) -> Callable:
  rules = [r for r in rules if r is not None]
  return lambda xy: jnp.all(jnp.stack([r(xy) for r in rules]), 0)


# ---------------------------------------------------------------------------------------------
# Discrete draws from pools (static numpy int arrays of OBJECTS / TEXTURES indices).

def choice(rs: base.Stream, pool) -> jnp.ndarray:
  """A uniform member of `pool` (int [N]), int32 []. `rs`: a Stream or a PRNG key."""
  pool = jnp.asarray(pool, jnp.int32)
  rs = base.as_stream(rs, 1)
  return pool[rs.randint((), 0, pool.shape[0])]


def choice_masked(rs: base.Stream, pool, allowed):
  """A uniform member of `pool` among `allowed` (bool [N]): (int32 [], ok [])."""
  pool = jnp.asarray(pool, jnp.int32)
  rs = base.as_stream(rs, pool.shape[0])
  i = jnp.argmax(jnp.where(allowed, rs.gumbel(pool.shape), -jnp.inf))
  return pool[i], jnp.any(allowed)


def choice_distinct(rs: base.Stream, pool, n: int) -> jnp.ndarray:
  """n distinct members of `pool` in uniformly random order (without replacement), int32 [n]."""
  pool = jnp.asarray(pool, jnp.int32)
  rs = base.as_stream(rs, pool.shape[0])
  return pool[jnp.argsort(-rs.gumbel(pool.shape))[:n]]


def choice_pair(rs: base.Stream, pool_a, pool_b, allowed):
  """A uniform pair from pool_a x pool_b among `allowed` (bool [A, B]): (a, b, ok)."""
  pa, pb = jnp.asarray(pool_a, jnp.int32), jnp.asarray(pool_b, jnp.int32)
  rs = base.as_stream(rs, int(np.prod(allowed.shape)))
  g = rs.gumbel(allowed.shape)
  i = jnp.argmax(jnp.where(allowed, g, -jnp.inf).reshape(-1))
  return pa[i // pb.shape[0]], pb[i % pb.shape[0]], jnp.any(allowed)


def isin(x, pool) -> jnp.ndarray:
  """Elementwise membership of x (int [...]) in `pool`."""
  return jnp.any(jnp.asarray(x)[..., None] == jnp.asarray(pool, jnp.int32), -1)
