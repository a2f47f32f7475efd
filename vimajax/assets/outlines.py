"""Hand-written 2-D outlines of the objects (spec §3.3) in the object frame, shared by the visual
meshes (`vimajax.assets.meshes`) and the collision boxes (`vimajax.assets.collision`).

Frame convention (vimajax/layout.py): origin at the centre of the bounding box; an outline's bounds
equal `ObjectType.extent` in xy. Letters and other glyphs are laid out with the glyph's "up" along
+y (the spec's footprints put the letters' tall side on y). Deterministic; no files.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import shapely
from shapely import affinity
from shapely.geometry import LineString, Point, Polygon, box as sbox

from vimajax.assets.encyclopedia import OBJECTS, get_object

_E = 0.01  # strokes run this far past the glyph box and are clipped flat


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


def container_parts(ext, th=0.002):
  """(extents, centre) of a container's floor and 4 walls of thickness `th`."""
  x, y, z = ext
  return [((x, y, th), (0, 0, -z / 2 + th / 2)),
          ((th, y, z), (x / 2 - th / 2, 0, 0)), ((th, y, z), (-x / 2 + th / 2, 0, 0)),
          ((x, th, z), (0, y / 2 - th / 2, 0)), ((x, th, z), (0, -y / 2 + th / 2, 0))]


def bars_outline(o):
  """The outline of square, frame or three-sided rectangle `o` (an ObjectType) as bars."""
  x, y, _ = o.extent
  if o.kind == "square":
    bars = [sbox(0.08, -0.1, 0.12, 0.1), sbox(-0.12, -0.1, -0.08, 0.1),
            sbox(-0.1, 0.08, 0.1, 0.12), sbox(-0.1, -0.12, 0.1, -0.08)]
  elif o.kind == "frame":
    return sbox(-x / 2, -y / 2, x / 2, y / 2).difference(sbox(-0.081, -0.081, 0.081, 0.081))
  else:  # three-sided rectangle: back bar at y=-0.1 (x in +-0.1), sides at x=+-0.1, open at +y
    bars = [sbox(-0.1, -0.12, 0.1, -0.08), sbox(0.08, -0.1, 0.12, 0.1), sbox(-0.12, -0.1, -0.08, 0.1)]
  return shapely.union_all(bars)
