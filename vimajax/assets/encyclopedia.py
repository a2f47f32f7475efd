"""VIMA-Bench object and texture encyclopedia as plain data (spec §3.1, §3.3, §4, §5, §7.0).

Pure Python, no heavy imports: tasks, world and renderer import it at module load.

Geometry convention (vimajax/layout.py): the object frame sits at the centre of the object's
bounding box, +z up, and `ObjectType.extent` gives the full extents (x, y, z) in metres of the
geometry built by `vimajax.assets.shapes` at scaling 1. `geometry_size` turns a sampled size and a
per-axis scaling into the extents a `Layout.size` must hold. `origin` is where VIMA-Bench's own
URDF origin lies in that frame (VIMA success radii are measured from it; bowl and pan are off-centre).
"""
from __future__ import annotations

import colorsys
import dataclasses
import math

Vec3 = tuple[float, float, float]
PI = math.pi


@dataclasses.dataclass(frozen=True)
class ObjectType:
  key: str  # enum name, e.g. "CAPITAL_LETTER_A"
  name: str  # prompt name, e.g. "letter A"
  kind: str  # geometry dispatch: kit, box, container, bowl, pan, pallet, frame, square, ...
  size_low: Vec3  # §3.1 sampling range (what tasks sample; not always the geometry)
  size_high: Vec3
  extent: Vec3  # full extents of the actual geometry at scaling 1 (§3.3)
  symmetry: float  # radians; 0 = rotation ignored, 2π = no symmetry
  profile: int  # -1 undetermined, 0 square-like, 1 circle-like
  movable: bool  # dragged / swept objects; False for base objects and sweep props
  mass: float = 0.1
  friction: float = 1.0
  collides: bool = True  # False: visual only (line, three-sided rectangle)
  size_follows_sample: bool = False  # template geometry whose extents follow the sampled size
  origin: Vec3 = (0.0, 0.0, 0.0)  # VIMA URDF origin in the vimajax object frame
  aliases: tuple[str, ...] = ()
  novel_names: tuple[str, ...] = ()


PROFILE_UNDETERMINED, PROFILE_SQUARE, PROFILE_CIRCLE = -1, 0, 1


def _kit(key, name, mult, footprint, height, symmetry, profile=-1, low=None, aliases=()):
  s = {1.8: (0.144, 0.036), 1.7: (0.136, 0.034), 1.6: (0.128, 0.032)}[mult]
  high = (s[0], s[0], s[1])
  low = high if low is None else low
  ext = (footprint[0], footprint[1], height)
  return ObjectType(key, name, "kit", low, high, ext, symmetry, profile, True,
                    origin=(0.0, 0.0, -height / 2), aliases=aliases)


_C45 = 0.05 / 1.1  # container rule: DIM_z = size_z / 1.1
_S16 = (0.128, 0.128, 0.032)

OBJECTS: tuple[ObjectType, ...] = (
    ObjectType("BOWL", "bowl", "bowl", (0.17, 0.17, 0.0), (0.17, 0.17, 0.0), (0.201, 0.201, 0.069),
               0.0, 1, False, origin=(0.0435, -0.0145, -0.0345)),
    ObjectType("BLOCK", "block", "box", (0.07,) * 3, (0.07,) * 3, (0.07,) * 3, PI / 4, 0, True,
               mass=0.01, size_follows_sample=True, aliases=("cube",)),
    ObjectType("SHORTER_BLOCK", "shorter block", "box", (0.07, 0.07, 0.03), (0.07, 0.07, 0.03),
               (0.07, 0.07, 0.03), PI / 4, 0, True, mass=0.01, size_follows_sample=True,
               aliases=("cube",)),
    ObjectType("PALLET", "pallet", "pallet", (0.21, 0.175, 0.035), (0.21, 0.175, 0.035),
               (0.21, 0.175, 0.02625), 0.0, 0, False),
    ObjectType("FRAME", "frame", "frame", (0.225, 0.225, 0.0), (0.225, 0.225, 0.0),
               (0.18, 0.18, 0.0015), 0.0, 0, False, novel_names=("zone",)),
    ObjectType("CONTAINER", "container", "container", (0.15, 0.15, 0.05), (0.17, 0.17, 0.05),
               (0.15, 0.15, _C45), 0.0, 0, False, friction=0.3, size_follows_sample=True),
    ObjectType("THREE_SIDED_RECTANGLE", "three-sided rectangle", "three_sided_rectangle",
               (0.2, 0.2, 0.0), (0.2, 0.2, 0.0), (0.24, 0.22, 0.001), 0.0, -1, False,
               collides=False, origin=(0.0, 0.01, 0.0)),
    ObjectType("SMALL_BLOCK", "small block", "box", (0.03,) * 3, (0.03,) * 3, (0.03,) * 3, 0.0, -1,
               True, mass=0.001, friction=0.5, size_follows_sample=True),
    ObjectType("LINE", "line", "line", (0.25, 0.04, 0.001), (0.25, 0.04, 0.001),
               (0.25, 0.04, 0.001), 0.0, -1, False, collides=False, size_follows_sample=True),
    ObjectType("SQUARE", "square", "square", (0.2, 0.04, 0.001), (0.2, 0.04, 0.001),
               (0.24, 0.24, 0.001), 0.0, 0, False),
    _kit("CAPITAL_LETTER_A", "letter A", 1.8, (0.0898, 0.1025), 0.0327, 2 * PI),
    _kit("CAPITAL_LETTER_E", "letter E", 1.8, (0.0575, 0.1021), 0.0327, 2 * PI),
    _kit("CAPITAL_LETTER_G", "letter G", 1.8, (0.0817, 0.1048), 0.0327, 2 * PI),
    _kit("CAPITAL_LETTER_M", "letter M", 1.7, (0.0918, 0.0965), 0.0309, 2 * PI),
    _kit("CAPITAL_LETTER_R", "letter R", 1.8, (0.0729, 0.1021), 0.0327, 2 * PI),
    _kit("CAPITAL_LETTER_T", "letter T", 1.8, (0.1080, 0.1080), 0.0327, 2 * PI),
    _kit("CAPITAL_LETTER_V", "letter V", 1.8, (0.0845, 0.1021), 0.0327, 2 * PI),
    _kit("CROSS", "cross", 1.6, (0.096, 0.096), 0.0291, PI),
    _kit("DIAMOND", "diamond", 1.6, (0.12, 0.096), 0.0291, PI),
    _kit("TRIANGLE", "triangle", 1.6, (0.096, 0.096), 0.0291, 2 * PI / 3),
    _kit("FLOWER", "flower", 1.8, (0.108, 0.108), 0.0327, PI / 2),
    _kit("HEART", "heart", 1.8, (0.1034, 0.095), 0.0327, 2 * PI),
    _kit("HEXAGON", "hexagon", 1.8, (0.0935, 0.108), 0.0327, PI / 3, low=_S16),
    _kit("PENTAGON", "pentagon", 1.8, (0.1029, 0.0978), 0.0327, 2 * PI / 5, low=_S16),
    _kit("L_BLOCK", "L-shaped block", 1.6, (0.096, 0.096), 0.0291, 2 * PI, aliases=("L-shape",)),
    _kit("RING", "ring", 1.6, (0.096, 0.096), 0.0291, 0.0, profile=1),
    _kit("ROUND", "round", 1.6, (0.096, 0.096), 0.0291, 0.0, profile=1),
    _kit("STAR", "star", 1.8, (0.1036, 0.1089), 0.0327, 2 * PI / 5, low=_S16),
    ObjectType("PAN", "pan", "pan", (0.16, 0.24, 0.03), (0.16, 0.24, 0.03), (0.293, 0.169, 0.042),
               0.0, 1, False, origin=(-0.0615, 0.0005, -0.007)),
    ObjectType("HANOI_STAND", "stand", "stand", (0.18, 0.54, 0.01), (0.18, 0.54, 0.01),
               (0.18, 0.54, 0.01), 0.0, -1, False),
    ObjectType("HANOI_DISK", "disk", "disk", (0.18, 0.18, 0.035), (0.18, 0.18, 0.035),
               (0.18, 0.18, 0.035), 0.0, 1, True),
)

OBJECT_NAMES: tuple[str, ...] = tuple(o.name for o in OBJECTS)
OBJECT_INDEX: dict[str, int] = {o.name: i for i, o in enumerate(OBJECTS)}


def _lookup(index: dict, kind: str, name: str, what: str = "names"):
  """index[name]; a ValueError listing the valid keys otherwise."""
  if name not in index:
    raise ValueError(f"unknown {kind} {name!r}; valid {what}: {', '.join(index)}")
  return index[name]


def object_index(name: str) -> int:
  """Index of a prompt name in OBJECTS; raises ValueError listing the valid names."""
  return _lookup(OBJECT_INDEX, "object", name)


def get_object(name: str) -> ObjectType:
  return OBJECTS[object_index(name)]


def geometry_size(name: str, sampled_size: Vec3 | None = None, scaling: Vec3 | float = 1.0) -> Vec3:
  """Full extents (what `Layout.size` holds) of an object built from `sampled_size` and `scaling`.

  Template objects (blocks, line, container) follow the sampled size (container height / 1.1, as
  the container rule of §3.2); every other object has fixed geometry `extent` and ignores it.
  """
  o = get_object(name)
  sc = (scaling,) * 3 if isinstance(scaling, (int, float)) else tuple(scaling)
  base = o.extent
  if o.size_follows_sample and sampled_size is not None:
    base = tuple(sampled_size)
    if o.kind == "container":
      base = (base[0], base[1], base[2] / 1.1)
  return tuple(float(b * s) for b, s in zip(base, sc))


# ----------------------------------------------------------------------------------------------
# Textures (§4)

@dataclasses.dataclass(frozen=True)
class Texture:
  name: str  # e.g. "red", "dark red and yellow stripe", "granite"
  rgb: tuple[float, float, float] | None  # 0-1 floats for colours, None for image textures
  kind: str  # "color" | "image"
  pattern: str  # "color", "stripe", "polka dot", "swirl", "paisley" or the single texture's name
  colors: tuple[str, ...]  # colour names an image texture is made of (dark names if dark)
  is_dark: bool


BASE_COLORS = {  # Tableau palette (§4.1), 0-255
    "blue": (78, 121, 167), "red": (255, 87, 89), "green": (89, 169, 79),
    "orange": (242, 142, 43), "yellow": (237, 201, 72), "purple": (176, 122, 161),
    "pink": (255, 157, 167), "cyan": (118, 183, 178), "olive": (128, 128, 0),
}
GRAY_RGB255 = (186, 176, 172)
SINGLE_TEXTURES = ("brick", "tiles", "wooden", "granite", "plastic", "polka dot", "checkerboard",
                   "tiger", "magma", "rainbow")
PAIRS = (("red", "yellow"), ("red", "green"), ("red", "blue"), ("red", "purple"),
         ("yellow", "green"), ("yellow", "blue"), ("yellow", "purple"), ("green", "blue"),
         ("green", "purple"), ("blue", "purple"))
SWIRL_COLORS = ("red", "yellow", "green", "blue", "purple")


def darken(rgb01: tuple[float, float, float]) -> tuple[float, float, float]:
  """§4.1 rule: HSV value lowered by 0.3 (floored at 0)."""
  h, s, v = colorsys.rgb_to_hsv(*rgb01)
  return colorsys.hsv_to_rgb(h, s, max(v - 0.3, 0.0))


def _color(name: str, dark: bool) -> Texture:
  rgb = tuple(c / 255 for c in BASE_COLORS[name])
  return Texture(("dark " if dark else "") + name, darken(rgb) if dark else rgb, "color", "color",
                 (), dark)


def _image(pattern: str, cols: tuple[str, ...], dark: bool) -> Texture:
  body = " and ".join(cols) + " " + pattern
  cs = tuple(("dark " if dark else "") + c for c in cols)
  return Texture(("dark " if dark else "") + body, None, "image", pattern, cs, dark)


def _build_textures() -> tuple[Texture, ...]:
  t = [Texture(n, None, "image", n, (), False) for n in SINGLE_TEXTURES]
  for pattern in ("stripe", "polka dot"):
    for dark in (False, True):
      t += [_image(pattern, p, dark) for p in PAIRS]
  for dark in (False, True):
    t += [_image("swirl", (c,), dark) for c in SWIRL_COLORS]
  t += [_image("paisley", (c,), False) for c in SWIRL_COLORS]
  t += [_color(c, False) for c in BASE_COLORS]
  t += [_color(c, True) for c in BASE_COLORS if c != "olive"]
  t.append(Texture("gray", tuple(c / 255 for c in GRAY_RGB255), "color", "color", (), False))
  return tuple(t)


TEXTURES: tuple[Texture, ...] = _build_textures()  # 82 encyclopedia entries + "gray" (index 82)
NUM_ENCYCLOPEDIA_TEXTURES = 82
GRAY = len(TEXTURES) - 1
TEXTURE_NAMES: tuple[str, ...] = tuple(t.name for t in TEXTURES)
TEXTURE_INDEX: dict[str, int] = {t.name: i for i, t in enumerate(TEXTURES)}


def texture_index(name: str) -> int:
  """Index of a texture name in TEXTURES; raises ValueError listing the valid names."""
  return _lookup(TEXTURE_INDEX, "texture", name)


def get_texture(name: str) -> Texture:
  return TEXTURES[texture_index(name)]


def dark_variant(name: str) -> str:
  """The dark entry of a light or dark texture (a dark entry is its own darker variant)."""
  texture_index(name)
  dark = name if name.startswith("dark ") else "dark " + name
  if dark not in TEXTURE_INDEX:
    raise ValueError(f"texture {name!r} has no dark variant; textures with one: "
                     f"{', '.join(n[5:] for n in TEXTURE_NAMES if n.startswith('dark '))}")
  return dark


def light_variant(name: str) -> str:
  """The light entry of a light or dark texture; error for entries without a dark pair."""
  light = name[5:] if name.startswith("dark ") else name
  dark_variant(light)
  return light


# ----------------------------------------------------------------------------------------------
# Pools (§3.4, §4.3, §4.4, §5, §7.0): tuples of names; `*_ids` helpers give int index lists.

_LIGHT = tuple(n for n in TEXTURE_NAMES[:NUM_ENCYCLOPEDIA_TEXTURES] if "dark" not in n)
T49 = _LIGHT
T24, T25 = T49[:24], T49[24:]
T66 = tuple(n for c in ([k for k in BASE_COLORS if k != "olive"] +
                        [f"{a} and {b} stripe" for a, b in PAIRS] +
                        [f"{a} and {b} polka dot" for a, b in PAIRS] +
                        [f"{c} swirl" for c in SWIRL_COLORS])
            for n in (c, "dark " + c))

D19 = ("block", "L-shaped block", "letter A", "letter E", "letter G", "letter M", "letter R",
       "letter T", "letter V", "cross", "diamond", "triangle", "flower", "heart", "hexagon",
       "pentagon", "ring", "round", "star")
D18 = D19[1:]
D19S = ("shorter block",) + D19[1:]
ASYM9 = tuple(o.name for o in OBJECTS if o.symmetry == 2 * PI)
B6 = ("pan", "bowl", "frame", "square", "container", "pallet")
B5 = B6[1:]
B6_SCENE_UNDERSTANDING = ("bowl", "frame", "square", "container", "pallet", "pan")  # task 02 order
B6_SAME_TEXTURE = ("pan", "bowl", "container", "frame", "pallet", "square")  # tasks 14/15 order

SEEN_DRAGGED = ("letter A", "letter E", "letter G", "letter M", "letter T", "letter V", "block",
                "cross", "triangle", "flower", "heart", "ring", "pentagon", "L-shaped block")
SEEN_BASE = ("bowl", "frame", "container", "square")
ROTATE_SEEN = ("letter A", "letter E", "letter G", "letter M", "letter T", "letter V", "heart",
               "L-shaped block")
NOVEL_DRAGGED = ("letter R", "diamond", "hexagon", "round", "star")
NOVEL_BASE = ("pallet", "pan")
NOVEL_BASE_PICK_IN_ORDER = ("pallet",)
ROTATE_NOVEL = ("letter R",)
NOVEL_ADJ_SEEN_DRAGGED = tuple(n for n in SEEN_DRAGGED if n != "block")
SAME_SHAPE_SEEN_DRAGGED = ("shorter block",) + NOVEL_ADJ_SEEN_DRAGGED
SAME_SHAPE_NOVEL_DRAGGED = ("shorter block",) + NOVEL_DRAGGED
SWEEP_OBJECTS = ("small block", "three-sided rectangle", "line")

COLOR_SET_1 = (
    "red", "green", "yellow", "granite", "polka dot", "tiger", "rainbow", "red and yellow stripe",
    "yellow and green stripe", "red and yellow polka dot", "red and green polka dot",
    "red and blue polka dot", "yellow and blue polka dot", "green and blue polka dot",
    "red swirl", "green swirl", "red paisley", "yellow paisley", "green paisley")
COLOR_SET_2 = (
    "blue", "purple", "cyan", "olive", "tiles", "wooden", "plastic", "checkerboard",
    "red and blue stripe", "yellow and blue stripe", "red and purple stripe",
    "yellow and purple stripe", "green and purple stripe", "blue and purple stripe",
    "yellow and purple polka dot", "green and purple polka dot", "blue and purple polka dot",
    "purple swirl", "blue swirl", "blue paisley")
COLOR_SET_1_WITH_DARK = (
    "red", "green", "yellow", "dark red", "dark green", "dark yellow", "red and yellow stripe",
    "yellow and green stripe", "red and yellow polka dot", "red and green polka dot",
    "red and blue polka dot", "yellow and blue polka dot", "green and blue polka dot",
    "red swirl", "green swirl", "dark red and yellow stripe", "dark yellow and green stripe",
    "dark red and yellow polka dot", "dark red and green polka dot", "dark red and blue polka dot",
    "dark yellow and blue polka dot", "dark green and blue polka dot", "dark red swirl",
    "dark green swirl")
COLOR_SUBSET_1_WITH_DARK = tuple(n for c in (
    "blue", "purple", "cyan", "red and blue stripe", "yellow and blue stripe",
    "red and purple stripe", "yellow and purple stripe", "green and purple stripe",
    "blue and purple stripe", "yellow and purple polka dot", "green and purple polka dot",
    "blue and purple polka dot", "purple swirl", "blue swirl") for n in (c, "dark " + c))
NOVEL_TEXTURES = tuple(n for n in T49 if n not in COLOR_SET_1 + COLOR_SET_2)

OBJECT_POOLS = {
    "D19": D19, "D18": D18, "D19S": D19S, "ASYM9": ASYM9, "B6": B6, "B5": B5,
    "B6_SCENE_UNDERSTANDING": B6_SCENE_UNDERSTANDING, "B6_SAME_TEXTURE": B6_SAME_TEXTURE,
    "SEEN_DRAGGED": SEEN_DRAGGED, "SEEN_BASE": SEEN_BASE, "ROTATE_SEEN": ROTATE_SEEN,
    "NOVEL_DRAGGED": NOVEL_DRAGGED, "NOVEL_BASE": NOVEL_BASE,
    "NOVEL_BASE_PICK_IN_ORDER": NOVEL_BASE_PICK_IN_ORDER, "ROTATE_NOVEL": ROTATE_NOVEL,
    "NOVEL_ADJ_SEEN_DRAGGED": NOVEL_ADJ_SEEN_DRAGGED,
    "SAME_SHAPE_SEEN_DRAGGED": SAME_SHAPE_SEEN_DRAGGED,
    "SAME_SHAPE_NOVEL_DRAGGED": SAME_SHAPE_NOVEL_DRAGGED, "SWEEP_OBJECTS": SWEEP_OBJECTS,
}
TEXTURE_POOLS = {
    "T24": T24, "T25": T25, "T49": T49, "T66": T66, "COLOR_SET_1": COLOR_SET_1,
    "COLOR_SET_2": COLOR_SET_2, "COLOR_SET_1_WITH_DARK": COLOR_SET_1_WITH_DARK,
    "COLOR_SUBSET_1_WITH_DARK": COLOR_SUBSET_1_WITH_DARK, "NOVEL_TEXTURES": NOVEL_TEXTURES,
}


def object_ids(names) -> list[int]:
  """OBJECTS indices of a pool (tuple of names or a key of OBJECT_POOLS)."""
  if isinstance(names, str):
    names = _lookup(OBJECT_POOLS, "object pool", names, "pools")
  return [object_index(n) for n in names]


def texture_ids(names) -> list[int]:
  """TEXTURES indices of a pool (tuple of names or a key of TEXTURE_POOLS)."""
  if isinstance(names, str):
    names = _lookup(TEXTURE_POOLS, "texture pool", names, "pools")
  return [texture_index(n) for n in names]
