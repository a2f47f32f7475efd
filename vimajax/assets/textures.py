"""Procedural texture images and colours for every TEXTURES entry (spec §4), numpy only.

`texture_image(name, size)` -> uint8 [size, size, 3], deterministic (seeded by the name, crc32),
tileable, drawn in image coordinates (row, col) = (v, u) of `shapes.visual_uv`. Dark image textures
are the light image with every pixel darkened by the §4.1 HSV rule (V - 0.3), so a dark stripe is
exactly the two dark colours. Plain colours (and "gray") are flat images of their RGB.
"""
from __future__ import annotations

import functools
import textwrap
import zlib

import numpy as np

from vimajax.assets.encyclopedia import BASE_COLORS, TEXTURES, get_texture

_WHITE = np.ones(3)


def _rgb(name: str) -> np.ndarray:
  t = get_texture(name)
  if t.rgb is None:
    raise ValueError(f"{name!r} is an image texture, not a colour")
  return np.asarray(t.rgb, np.float64)


def _grid(size):
  v, u = np.meshgrid(np.arange(size) / size, np.arange(size) / size, indexing="ij")
  return u, v


def _noise(size, cells, rng, octaves=4):
  """Tileable value noise in [0, 1]: `octaves` layers of bilinearly upsampled periodic grids."""
  out = np.zeros((size, size))
  amp, total = 1.0, 0.0
  for o in range(octaves):
    c = cells * 2 ** o
    g = rng.random((c, c))
    x = np.arange(size) * c / size
    i0 = np.floor(x).astype(int) % c
    i1 = (i0 + 1) % c
    f = x - np.floor(x)
    f = f * f * (3 - 2 * f)
    rows = g[i0] * (1 - f)[:, None] + g[i1] * f[:, None]
    layer = rows[:, i0] * (1 - f)[None] + rows[:, i1] * f[None]
    out += amp * layer
    total += amp
    amp *= 0.5
  return out / total


def _mix(a, b, t):
  t = np.asarray(t)[..., None]
  return np.asarray(a) * (1 - t) + np.asarray(b) * t


def _darken_image(img):
  """Per-pixel HSV V - 0.3 (floored at 0); hue and saturation kept, as §4.1's rule."""
  v = img.max(-1, keepdims=True)
  nv = np.maximum(v - 0.3, 0.0)
  return img * np.where(v > 0, nv / np.maximum(v, 1e-9), 0.0)


# ---------------------------------------------------------------------------------------------
# Single textures

def _brick(s, rng):
  u, v = _grid(s)
  rows = 8
  r = np.floor(v * rows)
  uu = u * 4 + 0.5 * (r % 2)
  col = np.floor(uu)
  fu, fv = uu - col, v * rows - r
  mortar = (fu < 0.05) | (fv < 0.1)
  tint = rng.random((rows, 9))[r.astype(int) % rows, col.astype(int) % 9]
  n = _noise(s, 16, rng)
  brick = _mix([0.55, 0.2, 0.13], [0.75, 0.36, 0.24], 0.6 * tint + 0.4 * n)
  return np.where(mortar[..., None], _mix([0.72, 0.7, 0.66], [0.85, 0.83, 0.8], n), brick)


def _tiles(s, rng):
  u, v = _grid(s)
  k = 4
  fu, fv = (u * k) % 1, (v * k) % 1
  grout = (fu < 0.04) | (fv < 0.04)
  tint = rng.random((k, k))[np.floor(v * k).astype(int), np.floor(u * k).astype(int)]
  n = _noise(s, 8, rng)
  tile = _mix([0.78, 0.84, 0.88], [0.9, 0.93, 0.95], 0.5 * tint + 0.5 * n)
  bevel = np.minimum(np.minimum(fu, 1 - fu), np.minimum(fv, 1 - fv))
  tile = tile * (0.88 + 0.12 * np.clip(bevel / 0.08, 0, 1))[..., None]
  return np.where(grout[..., None], np.full(3, 0.4), tile)


def _wooden(s, rng):
  u, v = _grid(s)
  n = _noise(s, 4, rng, 5)
  grain = np.sin(2 * np.pi * (6 * u + 2.5 * n + 0.15 * np.sin(2 * np.pi * v)))
  fine = _noise(s, 64, rng, 2)
  t = 0.5 + 0.35 * grain + 0.15 * (fine - 0.5)
  return _mix([0.93, 0.8, 0.6], [0.75, 0.55, 0.34], np.clip(t, 0, 1))


def _granite(s, rng):
  base = _noise(s, 32, rng, 3)
  img = _mix([0.55, 0.53, 0.53], [0.78, 0.76, 0.75], base)
  for col, thr, cells in (([0.08, 0.08, 0.09], 0.74, 64), ([0.75, 0.55, 0.5], 0.76, 48),
                          ([0.95, 0.95, 0.95], 0.78, 64)):
    spots = _noise(s, cells, rng, 2) > thr
    img = np.where(spots[..., None], np.asarray(col), img)
  return img


def _plastic(s, rng):
  u, v = _grid(s)
  n = _noise(s, 64, rng, 2)
  sheen = 0.5 + 0.5 * np.cos(2 * np.pi * (u + v))
  return _mix([0.32, 0.62, 0.85], [0.55, 0.8, 0.95], 0.25 * sheen + 0.2 * n)


def _dots(s, bg, fg, per=5, radius=0.36):
  u, v = _grid(s)
  gu, gv = u * per, v * per
  row = np.floor(gv)
  gu = gu + 0.5 * (row % 2)  # staggered rows
  du, dv = gu - np.floor(gu) - 0.5, gv - row - 0.5
  inside = du ** 2 + dv ** 2 < radius ** 2
  return np.where(inside[..., None], np.asarray(fg, float), np.asarray(bg, float))


def _checkerboard(s, rng):
  u, v = _grid(s)
  k = np.floor(u * 8) + np.floor(v * 8)
  return np.where((k % 2 == 0)[..., None], np.full(3, 0.95), np.full(3, 0.08))


def _tiger(s, rng):
  u, v = _grid(s)
  n = _noise(s, 4, rng, 4)
  wave = np.sin(2 * np.pi * (5 * v + 1.8 * n + 0.2 * np.sin(2 * np.pi * 2 * u)))
  fur = _mix([0.95, 0.55, 0.1], [1.0, 0.75, 0.35], _noise(s, 32, rng, 2))
  belly = (0.5 + 0.5 * np.sin(2 * np.pi * u)) ** 6
  fur = _mix(fur, [0.98, 0.93, 0.85], 0.6 * belly)
  return np.where((wave > 0.55)[..., None], np.full(3, 0.05), fur)


def _magma(s, rng):
  n = _noise(s, 4, rng, 5)
  ridge = 1 - np.abs(2 * _noise(s, 6, rng, 4) - 1)  # bright thin ridges = lava cracks
  heat = np.clip((ridge - 0.72) / 0.28, 0, 1) ** 1.5 + 0.25 * n
  heat = np.clip(heat, 0, 1)
  dark = _mix([0.05, 0.02, 0.02], [0.25, 0.05, 0.02], n)
  hot = _mix([0.9, 0.25, 0.02], [1.0, 0.9, 0.3], heat)
  return _mix(dark, hot, np.clip(heat * 1.6, 0, 1))


def _hsv_to_rgb(h, sat=0.85, val=0.95):
  k = (np.stack([5, 3, 1], -1) + h[..., None] * 6) % 6
  return val - val * sat * np.clip(np.minimum(k, 4 - k), 0, 1)


def _rainbow(s, rng):
  u, v = _grid(s)
  return _hsv_to_rgb(((u + v) / 2 * 2) % 1.0)


_SINGLE = {"brick": _brick, "tiles": _tiles, "wooden": _wooden, "granite": _granite,
           "plastic": _plastic, "checkerboard": _checkerboard, "tiger": _tiger, "magma": _magma,
           "rainbow": _rainbow,
           "polka dot": lambda s, rng: _dots(s, [0.96, 0.96, 0.94], [0.06, 0.06, 0.1], 4, 0.3)}


# ---------------------------------------------------------------------------------------------
# Two-colour and one-colour patterns

def _stripe(s, c1, c2, n=6):
  u, v = _grid(s)
  k = np.floor((u + v) * n) % 2  # diagonal stripes, tileable
  return np.where((k == 0)[..., None], c1, c2)


def _swirl(s, c):
  u, v = _grid(s)
  x, y = 2 * u - 1, 2 * v - 1
  r, th = np.hypot(x, y), np.arctan2(y, x)
  arms = np.sin(3 * th + 14 * r)
  light = _mix(c, _WHITE, 0.75)
  return _mix(c, light, np.clip(0.5 + 1.5 * arms, 0, 1))


def _paisley(s, c, rng):
  u, v = _grid(s)
  img = np.broadcast_to(np.asarray([0.97, 0.94, 0.86]), (s, s, 3)).copy()
  edge = np.asarray(c) * 0.55
  per = 3
  for iy in range(per):
    for ix in range(per):
      cx, cy = (ix + 0.5 + 0.5 * (iy % 2)) / per, (iy + 0.5) / per
      ang = (0.6 + 1.4 * ((ix + iy) % 2)) * np.pi
      du = (u - cx + 0.5) % 1 - 0.5
      dv = (v - cy + 0.5) % 1 - 0.5
      x = (np.cos(ang) * du + np.sin(ang) * dv) * per
      y = (-np.sin(ang) * du + np.cos(ang) * dv) * per
      # teardrop: discs of shrinking radius along a curled spine (a comma with a curled tail)
      d_out = np.full(x.shape, np.inf)
      d_in = np.full(x.shape, np.inf)
      for k in np.linspace(0.0, 1.0, 24):
        th = np.pi - 1.15 * np.pi * k
        px, py = 0.26 + 0.26 * np.cos(th) - 0.15, 0.26 * np.sin(th) - 0.05
        rad = 0.2 * (1 - k) ** 0.9 + 0.012
        dist = np.hypot(x - px, y - py)
        d_out = np.minimum(d_out, dist - rad)
        d_in = np.minimum(d_in, dist - (rad - 0.045))
      eye = np.hypot(x + 0.15, y + 0.05) < 0.06
      img = np.where((d_out < 0)[..., None], edge, img)
      img = np.where((d_in < 0)[..., None], np.asarray(c), img)
      img = np.where(eye[..., None], np.asarray([0.97, 0.94, 0.86]), img)
  dots = _dots(s, [0, 0, 0], [1, 1, 1], 9, 0.08)[..., 0] > 0.5
  bg = np.all(np.isclose(img, [0.97, 0.94, 0.86]), -1) & dots
  return np.where(bg[..., None], np.asarray(c) * 0.9 + 0.1, img)


def _light_image(name, s):
  t = get_texture(name)
  rng = np.random.default_rng(zlib.crc32(name.encode()))
  if t.kind == "color":
    return np.broadcast_to(np.asarray(t.rgb), (s, s, 3))
  if not t.colors:  # the 10 single image textures
    return _SINGLE[t.pattern](s, rng)
  cols = [_rgb(c) for c in t.colors]
  if t.pattern == "stripe":
    return _stripe(s, *cols)
  if t.pattern == "polka dot":
    return _dots(s, cols[0], cols[1])
  if t.pattern == "swirl":
    return _swirl(s, cols[0])
  if t.pattern == "paisley":
    return _paisley(s, cols[0], rng)
  raise ValueError(f"no generator for texture {name!r}")


@functools.lru_cache(maxsize=512)
def _image(name: str, size: int) -> np.ndarray:
  t = get_texture(name)
  if t.is_dark and t.kind == "image":
    img = _darken_image(_light_image(name[len("dark "):], size))
  else:
    img = _light_image(name, size)
  out = np.clip(np.round(np.asarray(img) * 255), 0, 255).astype(np.uint8)
  out.setflags(write=False)
  return out


def texture_image(name: str, size: int = 256) -> np.ndarray:
  """uint8 [size, size, 3] image of any TEXTURES entry (plain colours give a flat image)."""
  if not isinstance(size, int) or size < 8:
    raise ValueError(f"size must be an int >= 8, got {size!r}")
  return _image(name, size).copy()


def texture_rgb(name: str) -> tuple[float, float, float]:
  """RGB (0-1) of a plain-colour entry; ValueError listing the colour names otherwise."""
  t = get_texture(name)
  if t.rgb is None:
    raise ValueError(f"{name!r} is an image texture; colour entries: "
                     f"{', '.join(x.name for x in TEXTURES if x.rgb is not None)}")
  return t.rgb


@functools.lru_cache(maxsize=None)
def mean_rgb(name: str) -> tuple[float, float, float]:
  """Mean RGB (0-1) of any entry: the colour itself, or the mean of its 128 px image."""
  t = get_texture(name)
  if t.rgb is not None:
    return t.rgb
  return tuple(float(c) for c in _image(name, 128).reshape(-1, 3).mean(0) / 255)


def texture_stack(size: int = 64) -> np.ndarray:
  """uint8 [len(TEXTURES), size, size, 3] images of every entry in TEXTURES order."""
  return np.stack([_image(t.name, size) for t in TEXTURES])


def textures_sheet(path: str, cols: int = 10, cell: int = 112) -> None:
  """Contact sheet PNG of every entry (82 + gray) with its name."""
  from PIL import Image, ImageDraw
  rows = -(-len(TEXTURES) // cols)
  lab = 22
  sheet = Image.new("RGB", (cols * cell, rows * (cell + lab)), (30, 30, 30))
  draw = ImageDraw.Draw(sheet)
  for i, t in enumerate(TEXTURES):
    r, c = divmod(i, cols)
    x0, y0 = c * cell, r * (cell + lab)
    sheet.paste(Image.fromarray(_image(t.name, cell - 4)), (x0 + 2, y0 + 2))
    lines = textwrap.wrap(t.name, 19)[:2]
    draw.text((x0 + 2, y0 + cell - 1), "\n".join(lines), fill=(255, 255, 255), spacing=0)
  sheet.save(path)
