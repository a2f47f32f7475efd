"""Visual meshes of the objects, their top-down UVs and silhouettes (spec §3.3).

Built from the outlines of `vimajax.assets.outlines` (no mesh files, no downloads), deterministic;
a mesh's extents equal `ObjectType.extent` exactly, origin at the centre of its bounding box.
"""
from __future__ import annotations

import functools
import math

import numpy as np
import trimesh
from shapely.geometry import Polygon

from vimajax.assets.encyclopedia import OBJECTS, get_object
from vimajax.assets.outlines import bars_outline, container_parts, footprint


def _box(ext, center=(0.0, 0.0, 0.0)):
  return trimesh.creation.box(extents=ext, transform=trimesh.transformations.translation_matrix(center))


def _extrude(poly, h):
  m = trimesh.creation.extrude_polygon(poly.simplify(0), h)  # drop collinear points (T-joints)
  m.apply_translation((0.0, 0.0, -h / 2))
  return m


def _revolve(profile, sections=40):
  """Closed (r, z) profile, from the axis out and back to the axis, revolved about +z."""
  return trimesh.creation.revolve(np.asarray(profile, float), sections=sections)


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
    return trimesh.util.concatenate([_box(e, c) for e, c in container_parts(o.extent)])
  if k in ("square", "frame", "three_sided_rectangle"):
    return _extrude(bars_outline(o), z)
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
