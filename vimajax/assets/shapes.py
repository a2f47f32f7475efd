"""Object geometry: 2-D footprints, visual meshes, UVs and box collision pieces (spec §3.3).

Everything is built here from hand-written outlines (no mesh files, no downloads) and is
deterministic. Frame convention (vimajax/layout.py): origin at the centre of the bounding box, +z
up; a mesh's extents equal `ObjectType.extent` exactly. Letters and other glyphs are laid out with
the glyph's "up" along +y (the spec's footprints put the letters' tall side on y).

Collision pieces are boxes, rows (pos xyz, quat wxyz, half-size xyz) in the object frame:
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
import trimesh
from shapely import affinity
from shapely.geometry import LineString, Point, Polygon, box as sbox

from vimajax.assets.encyclopedia import OBJECTS, get_object

MAX_BOXES = 5
HULL_STRIPS = 3
MODES = ("hull", "parts")
_E = 0.01  # strokes run this far past the glyph box and are clipped flat


# ---------------------------------------------------------------------------------------------
# Footprints: (polygon, strokes). Strokes are (p0, p1, width) segments whose flat-capped buffers,
# clipped to the glyph box, make up the outline.

def _strokes_outline(strokes, X, Y):
  u = shapely.union_all([LineString([a, b]).buffer(w / 2, cap_style="flat") for a, b, w in strokes])
  return u.intersection(sbox(-X, -Y, X, Y))


def _letter_strokes(letter, X, Y):
  t = 0.021
  e = _E
  return {
      "A": [((-X + 0.3 * t, -Y - e), (0.0, Y + e), t), ((X - 0.3 * t, -Y - e), (0.0, Y + e), t),
            ((-0.6 * X, -0.3 * Y), (0.6 * X, -0.3 * Y), 0.85 * t)],
      "E": [((-X + t / 2, -Y - e), (-X + t / 2, Y + e), t), ((-X, Y - t / 2), (X + e, Y - t / 2), t),
            ((-X, 0.0), (0.75 * X, 0.0), 0.9 * t), ((-X, -Y + t / 2), (X + e, -Y + t / 2), t)],
      "G": [((-X + t / 2, -Y - e), (-X + t / 2, Y + e), t), ((-X, Y - t / 2), (X + e, Y - t / 2), t),
            ((-X, -Y + t / 2), (X + e, -Y + t / 2), t), ((X - t / 2, -Y), (X - t / 2, 0.15 * Y), t),
            ((0.0, 0.15 * Y - t / 2), (X, 0.15 * Y - t / 2), 0.9 * t)],
      "M": [((-X + t / 2, -Y - e), (-X + t / 2, Y + e), t), ((X - t / 2, -Y - e), (X - t / 2, Y + e), t),
            ((-X + t / 2, Y + e), (0.0, -0.35 * Y), t), ((X - t / 2, Y + e), (0.0, -0.35 * Y), t)],
      "R": [((-X + t / 2, -Y - e), (-X + t / 2, Y + e), t), ((-X, Y - t / 2), (X - t / 2, Y - t / 2), t),
            ((X - t / 2, Y), (X - t / 2, 0.0), t), ((-X, 0.05 * Y), (X - t / 2, 0.05 * Y), t),
            ((-0.15 * X, 0.05 * Y), (X - 0.35 * t, -Y - e), t)],
      "T": [((-X - e, Y - 0.55 * t), (X + e, Y - 0.55 * t), 1.1 * t), ((0.0, -Y - e), (0.0, Y), 1.1 * t)],
      "V": [((-X + 0.3 * t, Y + e), (0.0, -Y - e), 1.05 * t), ((X - 0.3 * t, Y + e), (0.0, -Y - e), 1.05 * t)],
      "L": [((-X + 0.019, -Y - e), (-X + 0.019, Y + e), 0.038),
            ((-X - e, -Y + 0.019), (X + e, -Y + 0.019), 0.038)],
      "+": [((-X - e, 0.0), (X + e, 0.0), 0.034), ((0.0, -Y - e), (0.0, Y + e), 0.034)],
  }[letter]


def _regular(n, phase, r_out, r_in=None):
  k = 2 * n if r_in else n
  pts = []
  for i in range(k):
    r = r_out if (r_in is None or i % 2 == 0) else r_in
    a = phase + 2 * math.pi * i / k
    pts.append((r * math.cos(a), r * math.sin(a)))
  return Polygon(pts)


def _fit(poly, fx, fy):
  """Scale and shift a polygon so its bounds are exactly [-fx/2, fx/2] x [-fy/2, fy/2]."""
  x0, y0, x1, y1 = poly.bounds
  poly = affinity.translate(poly, -(x0 + x1) / 2, -(y0 + y1) / 2)
  return affinity.scale(poly, fx / (x1 - x0), fy / (y1 - y0), origin=(0, 0))


_LETTERS = {"letter A": "A", "letter E": "E", "letter G": "G", "letter M": "M", "letter R": "R",
            "letter T": "T", "letter V": "V", "L-shaped block": "L", "cross": "+"}


@functools.lru_cache(maxsize=None)
def footprint(name: str):
  """(shapely polygon in the object frame, strokes or None) of a kitting shape."""
  o = get_object(name)
  if o.kind != "kit":
    raise ValueError(f"{name!r} is not a kitting shape; kitting shapes: "
                     f"{', '.join(p.name for p in OBJECTS if p.kind == 'kit')}")
  fx, fy = o.extent[0], o.extent[1]
  X, Y = fx / 2, fy / 2
  if name in _LETTERS:
    st = _letter_strokes(_LETTERS[name], X, Y)
    return _strokes_outline(st, X, Y), tuple(st)
  c = Point(0, 0)
  poly = {
      "diamond": lambda: Polygon([(1, 0), (0, 1), (-1, 0), (0, -1)]),
      "triangle": lambda: Polygon([(-1, -1), (1, -1), (0, 1)]),
      "hexagon": lambda: _regular(6, math.pi / 2, 1.0),
      "pentagon": lambda: _regular(5, math.pi / 2, 1.0),
      "star": lambda: _regular(5, 0.0, 1.0, 0.48),
      "round": lambda: c.buffer(1.0, quad_segs=16),
      "ring": lambda: c.buffer(1.0, quad_segs=16).difference(c.buffer(0.020 / 0.048, quad_segs=12)),
      "flower": lambda: shapely.union_all([c.buffer(0.5, quad_segs=8)] + [
          Point(0.52 * math.cos(a), 0.52 * math.sin(a)).buffer(0.34, quad_segs=10)
          for a in np.arange(4) * math.pi / 2]),
      "heart": lambda: shapely.union_all([
          Point(-0.5, 0.2).buffer(0.5, quad_segs=12), Point(0.5, 0.2).buffer(0.5, quad_segs=12),
          Polygon([(-0.96, 0.05), (0.0, -1.05), (0.96, 0.05), (0.0, 0.3)])]),
  }[name]()
  return _fit(poly, fx, fy), None


# ---------------------------------------------------------------------------------------------
# Visual meshes

def _box(ext, center=(0.0, 0.0, 0.0)):
  return trimesh.creation.box(extents=ext, transform=trimesh.transformations.translation_matrix(center))


def _extrude(poly, h):
  m = trimesh.creation.extrude_polygon(poly.simplify(0), h)  # drop collinear points (T-joints)
  m.apply_translation((0.0, 0.0, -h / 2))
  return m


def _revolve(profile, sections=40):
  """Closed (r, z) profile, from the axis out and back to the axis, revolved about +z."""
  return trimesh.creation.revolve(np.asarray(profile, float), sections=sections)


def _container_parts(ext, th=0.002):
  x, y, z = ext
  return [((x, y, th), (0, 0, -z / 2 + th / 2)),
          ((th, y, z), (x / 2 - th / 2, 0, 0)), ((th, y, z), (-x / 2 + th / 2, 0, 0)),
          ((x, th, z), (0, y / 2 - th / 2, 0)), ((x, th, z), (0, -y / 2 + th / 2, 0))]


def _bars_outline(o):
  x, y, _ = o.extent
  if o.kind == "square":
    bars = [sbox(0.08, -0.1, 0.12, 0.1), sbox(-0.12, -0.1, -0.08, 0.1),
            sbox(-0.1, 0.08, 0.1, 0.12), sbox(-0.1, -0.12, 0.1, -0.08)]
  elif o.kind == "frame":
    return sbox(-x / 2, -y / 2, x / 2, y / 2).difference(sbox(-0.081, -0.081, 0.081, 0.081))
  else:  # three-sided rectangle: back bar at y=-0.1 (x in +-0.1), sides at x=+-0.1, open at +y
    bars = [sbox(-0.1, -0.12, 0.1, -0.08), sbox(0.08, -0.1, 0.12, 0.1), sbox(-0.12, -0.1, -0.08, 0.1)]
  return shapely.union_all(bars)


def _pan():
  body = _revolve([(0, 0), (0.072, 0), (0.085, 0.028), (0.081, 0.028), (0.069, 0.004), (0, 0.004)])
  # handle side profile in (x, z), extruded along y
  handle = trimesh.creation.extrude_polygon(
      Polygon([(0.075, 0.016), (0.208, 0.036), (0.208, 0.042), (0.075, 0.026)]), 0.022)
  handle.apply_transform(trimesh.transformations.rotation_matrix(math.pi / 2, (1, 0, 0)))
  handle.apply_translation((0, 0.011, 0))
  return trimesh.util.concatenate([body, handle])


def _build_mesh(o):
  x, y, z = o.extent
  k = o.kind
  if k == "kit":
    return _extrude(footprint(o.name)[0], z)
  if k in ("box", "line", "stand"):
    return _box(o.extent)
  if k == "disk":
    return trimesh.creation.cylinder(radius=x / 2, height=z, sections=48)
  if k == "container":
    return trimesh.util.concatenate([_box(e, c) for e, c in _container_parts(o.extent)])
  if k in ("square", "frame", "three_sided_rectangle"):
    return _extrude(_bars_outline(o), z)
  if k == "pallet":
    slats = [_box((0.03, y, 0.006), (sx, 0, z / 2 - 0.003)) for sx in np.linspace(-x / 2 + 0.015, x / 2 - 0.015, 5)]
    runners = [_box((x, 0.022, z - 0.006), (0, sy, -0.003)) for sy in (-y / 2 + 0.011, 0.0, y / 2 - 0.011)]
    return trimesh.util.concatenate(slats + runners)
  if k == "bowl":
    return _revolve([(0, 0), (0.055, 0), (0.09, 0.035), (0.1005, 0.069), (0.0945, 0.069),
                     (0.084, 0.038), (0.05, 0.006), (0, 0.006)], sections=48)
  if k == "pan":
    return _pan()
  raise ValueError(f"no geometry for kind {k!r}")


def _fit_mesh(m, ext):
  lo, hi = m.bounds
  m.apply_translation(-(lo + hi) / 2)
  m.apply_scale(np.asarray(ext) / (hi - lo))
  return m


@functools.lru_cache(maxsize=None)
def _base_mesh(name):
  o = get_object(name)
  return _fit_mesh(_build_mesh(o), o.extent)


def visual_mesh(name: str, height_scale: float = 1.0) -> trimesh.Trimesh:
  """Visual mesh in the object frame, extents = extent * (1, 1, height_scale). A fresh copy."""
  if height_scale <= 0:
    raise ValueError(f"height_scale must be > 0, got {height_scale}")
  m = _base_mesh(name).copy()
  if height_scale != 1.0:
    m.apply_scale((1.0, 1.0, height_scale))
  return m


def visual_uv(mesh: trimesh.Trimesh) -> np.ndarray:
  """float32 [V, 2] planar top-down UVs: u = (x - xmin) / dx, v = (y - ymin) / dy, in [0, 1]."""
  lo, hi = mesh.bounds[:, :2]
  return ((mesh.vertices[:, :2] - lo) / np.maximum(hi - lo, 1e-9)).astype(np.float32)


def mesh_arrays(name: str, height_scale: float = 1.0):
  """(vertices float32 [V, 3], faces int32 [F, 3], uv float32 [V, 2]) ready for MjSpec meshes."""
  m = visual_mesh(name, height_scale)
  return m.vertices.astype(np.float32), m.faces.astype(np.int32), visual_uv(m)


# ---------------------------------------------------------------------------------------------
# Collision boxes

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
    return [_row(c, np.asarray(e) / 2) for e, c in _container_parts(o.extent)]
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


def silhouette(name: str, px_per_m: float = 1000.0, size: int = 320) -> np.ndarray:
  """uint8 [size, size] top-down silhouette (right = +x, up = +y); 0 = empty, brighter = higher."""
  from PIL import Image, ImageDraw
  m = visual_mesh(name)
  img = Image.new("L", (size, size), 0)
  draw = ImageDraw.Draw(img)
  xy = m.vertices[:, :2] * px_per_m
  xy = np.stack([xy[:, 0] + size / 2, size / 2 - xy[:, 1]], -1)
  up = np.nonzero(m.face_normals[:, 2] > 0.5)[0]  # top faces, so holes and open tops show
  z = m.vertices[m.faces[up], 2].mean(1)
  shade = 110 + 145 * (z - m.bounds[0, 2]) / max(m.extents[2], 1e-9)
  for i in np.argsort(z, kind="stable"):  # higher faces drawn last
    draw.polygon([tuple(p) for p in xy[m.faces[up[i]]]], fill=int(shade[i]))
  return np.asarray(img)


def shapes_sheet(path: str, cols: int = 8, cell: int = 160) -> None:
  """Contact sheet PNG of every object's top-down silhouette with its name (same px/m for all)."""
  from PIL import Image, ImageDraw
  rows = -(-len(OBJECTS) // cols)
  sheet = Image.new("RGB", (cols * cell, rows * (cell + 14)), (40, 40, 40))
  draw = ImageDraw.Draw(sheet)
  for i, o in enumerate(OBJECTS):
    scale = (cell - 8) / max(0.3, max(o.extent[:2]))  # one px/m for all but the stand
    sil = silhouette(o.name, scale, cell)
    r, c = divmod(i, cols)
    tile = Image.fromarray(np.stack([sil] * 3, -1))
    sheet.paste(tile, (c * cell, r * (cell + 14)))
    draw.text((c * cell + 3, r * (cell + 14) + cell), o.name, fill=(255, 255, 0))
  sheet.save(path)
