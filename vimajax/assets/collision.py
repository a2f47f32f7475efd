"""Box collision pieces of the objects (spec §3.3): rows (pos xyz, quat wxyz, half-size xyz) in
the object frame at scaling 1.

* mode "hull" (default, VIMA-faithful): PyBullet collides every mesh as its convex hull (§3.3), so
  kitting shapes, bowl, pan, frame and pallet get their convex hull cut into <= 3 axis-aligned
  strips (ring = solid disc). A suction cup at the centre of a V, L or ring grips, as in VIMA.
  All boxes are axis-aligned, so any per-axis scaling keeps them exact.
* mode "parts": concave pieces (letters as strokes, cross/L as 2 bars, frame/square as 4 bars,
  bowl as floor + 4 rim boxes). Slanted strokes are yawed boxes: scale them uniformly in xy.
Container = floor + 4 walls in both modes; the square is one 0.2 x 0.04 slab through the centre in
"hull" mode (the URDF quirk of §3.3); line and three-sided rectangle have none (visual only).
"""
from __future__ import annotations

import functools
import math

import numpy as np
import shapely
from shapely.geometry import LineString, Point, box as sbox

from vimajax.assets.encyclopedia import OBJECTS, get_object
from vimajax.assets.outlines import container_parts, footprint

MAX_BOXES = 5
HULL_STRIPS = 3
MODES = ("hull", "parts")



def _row(center, half, yaw=0.0):
  c, s = math.cos(yaw / 2), math.sin(yaw / 2)
  return [center[0], center[1], center[2], c, 0.0, 0.0, s, half[0], half[1], half[2]]


def _strips(poly, h, n=HULL_STRIPS):
  """Convex hull of `poly` as <= n axis-aligned strips; the axis giving the smaller error wins."""
  hull = poly.convex_hull
  x0, y0, x1, y1 = hull.bounds
  if hull.area > 0.995 * (x1 - x0) * (y1 - y0):
    return [_row(((x0 + x1) / 2, (y0 + y1) / 2, 0.0), ((x1 - x0) / 2, (y1 - y0) / 2, h / 2))]
  best = None
  for axis in (0, 1):
    rows, rects = [], []
    lo, hi = (x0, x1) if axis == 0 else (y0, y1)
    for a, b in zip(np.linspace(lo, hi, n + 1)[:-1], np.linspace(lo, hi, n + 1)[1:]):
      m = (a + b) / 2
      line = LineString([(m, y0 - 1), (m, y1 + 1)] if axis == 0 else [(x0 - 1, m), (x1 + 1, m)])
      c0, c1 = np.asarray(hull.intersection(line).bounds).reshape(2, 2)[:, 1 - axis]
      r = sbox(a, c0, b, c1) if axis == 0 else sbox(c0, a, c1, b)
      rects.append(r)
      rx0, ry0, rx1, ry1 = r.bounds
      rows.append(_row(((rx0 + rx1) / 2, (ry0 + ry1) / 2, 0.0), ((rx1 - rx0) / 2, (ry1 - ry0) / 2, h / 2)))
    err = shapely.union_all(rects).symmetric_difference(hull).area
    if best is None or err < best[0]:
      best = (err, rows)
  return best[1]


def _stroke_box(p0, p1, w, X, Y, h):
  """Largest box along a stroke that stays inside the glyph box (ends shrunk by bisection)."""
  p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
  d = p1 - p0
  inside = lambda s0, s1: all(abs(c[0]) <= X + 1e-7 and abs(c[1]) <= Y + 1e-7 for c in
                              LineString([p0 + s0 * d, p0 + s1 * d]).buffer(w / 2, cap_style="flat").exterior.coords)
  # box and rectangle are convex, so [s0, s1] fits iff both halves around the midpoint fit
  lo0, hi0 = 0.0, 0.5  # s0: hi0 always fits
  lo1, hi1 = 0.5, 1.0  # s1: lo1 always fits
  for _ in range(40):
    m0, m1 = (lo0 + hi0) / 2, (lo1 + hi1) / 2
    lo0, hi0 = (lo0, m0) if inside(m0, 0.5) else (m0, hi0)
    lo1, hi1 = (m1, hi1) if inside(0.5, m1) else (lo1, m1)
  s0, s1 = hi0, lo1
  a, b = p0 + s0 * d, p0 + s1 * d
  half = [np.linalg.norm(b - a) / 2, w / 2, h / 2]
  yaw = math.atan2(d[1], d[0]) % math.pi  # a box is symmetric under a half turn
  if abs(yaw - math.pi / 2) < 1e-6:  # axis-aligned strokes get yaw 0 (safe under xy scaling)
    yaw, half = 0.0, [half[1], half[0], half[2]]
  elif yaw < 1e-6 or yaw > math.pi - 1e-6:
    yaw = 0.0
  return _row(((a[0] + b[0]) / 2, (a[1] + b[1]) / 2, 0.0), half, yaw)


def _boxes(o, mode, strips):
  x, y, z = o.extent
  k = o.kind
  if not o.collides:
    return []
  if k == "kit":
    poly, strokes = footprint(o.name)
    if mode == "parts" and strokes is not None:
      return [_stroke_box(a, b, w, x / 2, y / 2, z) for a, b, w in strokes]
    return _strips(poly, z, strips)
  if k == "container":
    return [_row(c, np.asarray(e) / 2) for e, c in container_parts(o.extent)]
  if k == "square" and mode == "hull":
    return [_row((0, 0, 0), (0.1, 0.02, z / 2))]
  if k in ("square", "frame") and mode == "parts":
    b = 0.02 if k == "square" else 0.0045
    return [_row((x / 2 - b, 0, 0), (b, y / 2, z / 2)), _row((-x / 2 + b, 0, 0), (b, y / 2, z / 2)),
            _row((0, y / 2 - b, 0), (x / 2 - 2 * b, b, z / 2)), _row((0, -y / 2 + b, 0), (x / 2 - 2 * b, b, z / 2))]
  if k == "bowl" and mode == "parts":
    r, t = 0.07, 0.012
    return [_row((0, 0, -z / 2 + 0.003), (0.055, 0.055, 0.003))] + [
        _row((sx * r, sy * r, 0), (t / 2 + abs(sy) * r, t / 2 + abs(sx) * r, z / 2))
        for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1))]
  if k in ("bowl", "disk"):
    return _strips(Point(0, 0).buffer(x / 2, quad_segs=16), z, strips)
  if k == "pan":  # body disc (centred at VIMA's origin) + handle, both in the bbox frame
    cx, r = o.origin[0], 0.085 * o.extent[1] / 0.17
    body = _strips(Point(cx, 0).buffer(r, quad_segs=16), 0.028, min(strips, MAX_BOXES - 1))
    for row in body:
      row[2] = -z / 2 + 0.014
    hx0, hx1 = cx + 0.075, x / 2
    return body + [_row(((hx0 + hx1) / 2, 0, z / 2 - 0.013), ((hx1 - hx0) / 2, 0.011, 0.013))]
  return [_row((0, 0, 0), (x / 2, y / 2, z / 2))]  # boxes, pallet, frame hull, stand


def collision_boxes(name: str, mode: str = "hull", strips: int = HULL_STRIPS) -> np.ndarray:
  """float32 [K, 10] rows (pos xyz, quat wxyz, half-size xyz) at scaling 1; K <= MAX_BOXES.

  `strips` (1..MAX_BOXES) is how many boxes a convex hull is cut into: more is closer, but every
  box is one more MJX geom.
  """
  if mode not in MODES:
    raise ValueError(f"unknown collision mode {mode!r}; valid modes: {', '.join(MODES)}")
  if not 1 <= strips <= MAX_BOXES:
    raise ValueError(f"strips must be in 1..{MAX_BOXES}, got {strips}")
  return _box_rows(name, mode, strips).copy()


@functools.lru_cache(maxsize=None)
def _box_rows(name, mode, strips):
  rows = np.asarray(_boxes(get_object(name), mode, strips), np.float32).reshape(-1, 10)
  assert len(rows) <= MAX_BOXES, (name, len(rows))
  return rows


def box_table(mode: str = "hull", strips: int = HULL_STRIPS) -> np.ndarray:
  """float32 [len(OBJECTS), MAX_BOXES, 10], padded with zero rows (half-size 0 = unused)."""
  t = np.zeros((len(OBJECTS), MAX_BOXES, 10), np.float32)
  for i, o in enumerate(OBJECTS):
    rows = collision_boxes(o.name, mode, strips)
    t[i, :len(rows)] = rows
  return t


def num_boxes(mode: str = "hull", strips: int = HULL_STRIPS) -> np.ndarray:
  """int32 [len(OBJECTS)] used rows of `box_table(mode, strips)` per object (0 = no collision)."""
  return np.asarray([len(collision_boxes(o.name, mode, strips)) for o in OBJECTS], np.int32)
