"""Asset layer: encyclopedia data vs spec §3-5, meshes/boxes vs extents, procedural textures."""
import math

import numpy as np
import pytest
import shapely
from shapely.geometry import Point, Polygon

from vimajax.assets import encyclopedia as E
from vimajax.assets import shapes as S
from vimajax.assets import textures as T

SPEC_OBJECT_ORDER = (
    "bowl", "block", "shorter block", "pallet", "frame", "container", "three-sided rectangle",
    "small block", "line", "square", "letter A", "letter E", "letter G", "letter M", "letter R",
    "letter T", "letter V", "cross", "diamond", "triangle", "flower", "heart", "hexagon",
    "pentagon", "L-shaped block", "ring", "round", "star", "pan", "stand", "disk")
SPEC_FOOTPRINTS = {  # §3.3 table: footprint x, y and height (m)
    "letter A": (0.0898, 0.1025, 0.0327), "letter E": (0.0575, 0.1021, 0.0327),
    "letter G": (0.0817, 0.1048, 0.0327), "letter M": (0.0918, 0.0965, 0.0309),
    "letter R": (0.0729, 0.1021, 0.0327), "letter T": (0.1080, 0.1080, 0.0327),
    "letter V": (0.0845, 0.1021, 0.0327), "cross": (0.096, 0.096, 0.0291),
    "diamond": (0.12, 0.096, 0.0291), "triangle": (0.096, 0.096, 0.0291),
    "flower": (0.108, 0.108, 0.0327), "heart": (0.1034, 0.095, 0.0327),
    "hexagon": (0.0935, 0.108, 0.0327), "pentagon": (0.1029, 0.0978, 0.0327),
    "L-shaped block": (0.096, 0.096, 0.0291), "ring": (0.096, 0.096, 0.0291),
    "round": (0.096, 0.096, 0.0291), "star": (0.1036, 0.1089, 0.0327)}
SPEC_DARK = {"dark blue": (42.3, 65.6, 90.5), "dark red": (178.5, 60.9, 62.3),
             "dark green": (48.7, 92.5, 43.2), "dark orange": (165.5, 97.1, 29.4),
             "dark yellow": (160.5, 136.1, 48.8), "dark purple": (99.5, 69.0, 91.0),
             "dark pink": (178.5, 109.9, 116.9), "dark cyan": (68.7, 106.5, 103.6)}
SPEC_NOVEL_TEXTURES = {"brick", "magma", "red and green stripe", "green and blue stripe",
                       "red and purple polka dot", "yellow and green polka dot", "yellow swirl",
                       "purple paisley", "orange", "pink"}
NAMES = [o.name for o in E.OBJECTS]


# ---------------------------------------------------------------------------------- encyclopedia

def test_objects_order_and_fields():
  assert E.OBJECT_NAMES == SPEC_OBJECT_ORDER
  assert len({o.key for o in E.OBJECTS}) == len(E.OBJECTS)
  for name, ext in SPEC_FOOTPRINTS.items():
    o = E.get_object(name)
    assert o.extent == ext and o.kind == "kit" and o.movable and o.mass == 0.1
  assert E.ASYM9 == ("letter A", "letter E", "letter G", "letter M", "letter R", "letter T",
                     "letter V", "heart", "L-shaped block")
  square_like = {o.name for o in E.OBJECTS if o.profile == 0}
  assert square_like == {"block", "shorter block", "pallet", "frame", "container", "square"}
  assert {o.name for o in E.OBJECTS if o.profile == 1} == {"bowl", "pan", "ring", "round", "disk"}
  assert E.get_object("block").symmetry == pytest.approx(math.pi / 4)
  assert E.get_object("triangle").symmetry == pytest.approx(2 * math.pi / 3)
  assert E.get_object("container").friction == 0.3 and E.get_object("small block").friction == 0.5
  assert E.get_object("small block").mass == 0.001 and E.get_object("block").mass == 0.01
  assert not any(E.get_object(n).movable for n in E.B6 + ("line", "three-sided rectangle"))
  assert {n for n in NAMES if not E.get_object(n).collides} == {"line", "three-sided rectangle"}
  assert E.get_object("block").aliases == ("cube",) and E.get_object("frame").novel_names == ("zone",)


def test_geometry_size():
  assert E.geometry_size("container", (0.16, 0.17, 0.05)) == pytest.approx((0.16, 0.17, 0.05 / 1.1))
  assert E.geometry_size("letter A", (0.144, 0.144, 0.036), (1, 1, 0.35)) == pytest.approx(
      (0.0898, 0.1025, 0.0327 * 0.35))
  assert E.geometry_size("block", (0.07, 0.07, 0.07), 1.5) == pytest.approx((0.105,) * 3)
  assert E.geometry_size("square") == (0.24, 0.24, 0.001)


def test_lookup_errors_list_names():
  with pytest.raises(ValueError, match="letter A.*pan"):
    E.object_index("letter Z")
  with pytest.raises(ValueError, match="granite"):
    E.texture_index("grey")
  with pytest.raises(ValueError, match="D19"):
    E.object_ids("D20")
  with pytest.raises(ValueError, match="T49"):
    E.texture_ids("T50")
  assert E.object_index("pan") == NAMES.index("pan")


def test_texture_table():
  assert E.NUM_ENCYCLOPEDIA_TEXTURES == 82 and len(E.TEXTURES) == 83
  assert E.TEXTURES[E.GRAY].name == "gray"
  assert np.allclose(np.asarray(E.TEXTURES[E.GRAY].rgb) * 255, (186, 176, 172))
  enc = E.TEXTURES[:82]
  count = lambda f: sum(1 for t in enc if f(t))
  assert count(lambda t: t.pattern == "stripe") == 20 and count(lambda t: t.pattern == "polka dot" and t.colors) == 20
  assert count(lambda t: t.pattern == "swirl") == 10 and count(lambda t: t.pattern == "paisley") == 5
  assert count(lambda t: t.kind == "color") == 17 and count(lambda t: t.is_dark) == 33
  assert count(lambda t: t.kind == "image" and not t.colors) == 10
  for c, rgb in E.BASE_COLORS.items():
    assert E.get_texture(c).rgb == tuple(x / 255 for x in rgb)
  assert E.BASE_COLORS["red"] == (255, 87, 89) and E.BASE_COLORS["olive"] == (128, 128, 0)
  for name, rgb in SPEC_DARK.items():
    assert np.allclose(np.asarray(E.get_texture(name).rgb) * 255, rgb, atol=0.051), name
  assert E.get_texture("dark red and yellow stripe").colors == ("dark red", "dark yellow")


def test_light_dark_variants():
  assert E.dark_variant("red") == "dark red" and E.dark_variant("dark red") == "dark red"
  assert E.light_variant("dark blue swirl") == "blue swirl" and E.light_variant("red") == "red"
  for bad in ("granite", "olive", "red paisley"):
    with pytest.raises(ValueError, match="red and yellow stripe"):
      E.dark_variant(bad)
    with pytest.raises(ValueError):
      E.light_variant(bad)
  with pytest.raises(ValueError, match="valid names"):
    E.dark_variant("mauve")


def test_texture_pools():
  assert (len(E.T24), len(E.T25), len(E.T49), len(E.T66)) == (24, 25, 49, 66)
  assert E.T24[0] == "brick" and E.T24[-1] == "red and purple polka dot"
  assert E.T25[0] == "yellow and green polka dot" and E.T25[-1] == "olive"
  assert E.T25[16:] == ("blue", "red", "green", "orange", "yellow", "purple", "pink", "cyan", "olive")
  assert not any("dark" in n for n in E.T49) and len(set(E.T49)) == 49
  assert all(E.T66[2 * i + 1] == "dark " + E.T66[2 * i] for i in range(33))
  assert not {"olive", "granite", "red paisley"} & set(E.T66)
  assert (len(E.COLOR_SET_1), len(E.COLOR_SET_2)) == (19, 20)
  assert not set(E.COLOR_SET_1) & set(E.COLOR_SET_2)
  assert len(E.COLOR_SET_1_WITH_DARK) == 24 and len(E.COLOR_SUBSET_1_WITH_DARK) == 28
  assert set(E.COLOR_SET_1_WITH_DARK) <= set(E.T66) and set(E.COLOR_SUBSET_1_WITH_DARK) <= set(E.T66)
  assert set(E.NOVEL_TEXTURES) == SPEC_NOVEL_TEXTURES
  for key in E.TEXTURE_POOLS:
    ids = E.texture_ids(key)
    assert len(set(ids)) == len(ids) and E.GRAY not in ids


def test_object_pools():
  assert len(E.D19) == 19 and E.D18 == E.D19[1:] and "block" not in E.D18
  assert E.D19S[0] == "shorter block" and E.D19S[1:] == E.D18
  assert E.B6 == ("pan", "bowl", "frame", "square", "container", "pallet") and "pan" not in E.B5
  assert set(E.B6_SCENE_UNDERSTANDING) == set(E.B6_SAME_TEXTURE) == set(E.B6)
  assert len(E.SEEN_DRAGGED) == 14 and len(E.SEEN_BASE) == 4 and len(E.ROTATE_SEEN) == 8
  assert not set(E.SEEN_DRAGGED) & set(E.NOVEL_DRAGGED) and not set(E.SEEN_BASE) & set(E.NOVEL_BASE)
  assert set(E.SEEN_DRAGGED) | set(E.NOVEL_DRAGGED) == set(E.D19)
  assert set(E.ROTATE_SEEN) | set(E.ROTATE_NOVEL) == set(E.ASYM9)
  assert len(E.NOVEL_ADJ_SEEN_DRAGGED) == 13 and "block" not in E.NOVEL_ADJ_SEEN_DRAGGED
  for pool in (E.SAME_SHAPE_SEEN_DRAGGED, E.SAME_SHAPE_NOVEL_DRAGGED):  # §7.15 requirement
    profiles = {E.get_object(n).profile for n in pool}
    assert 0 in profiles and profiles - {0}
  for key in E.OBJECT_POOLS:
    assert len(set(E.object_ids(key))) == len(E.OBJECT_POOLS[key])


# ---------------------------------------------------------------------------------------- shapes

@pytest.mark.parametrize("name", NAMES)
def test_visual_mesh_extents(name):
  o = E.get_object(name)
  m = S.visual_mesh(name)
  assert np.allclose(m.extents, o.extent, atol=1e-6)
  assert np.allclose(m.bounds.sum(0), 0, atol=1e-6)  # frame at the bbox centre
  assert len(m.faces) < 2000 and m.is_watertight
  tall = S.visual_mesh(name, height_scale=2.4)
  assert np.allclose(tall.extents, np.asarray(o.extent) * (1, 1, 2.4), atol=1e-6)
  assert np.allclose(S.visual_mesh(name).vertices, m.vertices)  # cached base is not mutated
  uv = S.visual_uv(m)
  assert uv.shape == (len(m.vertices), 2) and uv.min() >= 0 and uv.max() <= 1
  assert np.allclose(uv.min(0), 0) and np.allclose(uv.max(0), 1)
  v, f, uv2 = S.mesh_arrays(name)
  assert v.dtype == np.float32 and f.dtype == np.int32 and f.max() < len(v) and uv2.shape == (len(v), 2)


def test_mesh_build_deterministic():
  before = {n: S.visual_mesh(n).vertices.copy() for n in ("letter R", "flower", "pan", "bowl")}
  S._base_mesh.cache_clear()
  S.footprint.cache_clear()
  for n, v in before.items():
    assert np.array_equal(S.visual_mesh(n).vertices, v)
  with pytest.raises(ValueError, match="height_scale"):
    S.visual_mesh("block", 0.0)
  with pytest.raises(ValueError, match="letter A"):
    S.visual_mesh("letter Q")


def test_footprints_recognisable():
  fp = lambda n: S.footprint(n)[0]
  assert not fp("ring").contains(Point(0, 0)) and fp("round").contains(Point(0, 0))
  assert len(fp("ring").interiors) == 1
  assert fp("ring").area == pytest.approx(math.pi * (0.048 ** 2 - 0.02 ** 2), rel=0.02)
  assert not fp("letter V").contains(Point(0, 0)) and not fp("L-shaped block").contains(Point(0.02, 0.02))
  assert fp("cross").contains(Point(0, 0)) and not fp("cross").contains(Point(0.04, 0.04))
  assert len(fp("letter A").interiors) == 1 and len(fp("letter R").interiors) == 1
  assert len(fp("letter E").interiors) == 0 and len(fp("hexagon").exterior.coords) == 7
  for n in SPEC_FOOTPRINTS:  # letters and outlines are not their bounding box
    o = E.get_object(n)
    frac = fp(n).area / (o.extent[0] * o.extent[1])
    assert 0.3 < frac < (0.95 if n not in ("round", "ring") else 0.8), (n, frac)
  with pytest.raises(ValueError, match="kitting shapes"):
    S.footprint("bowl")


def _box_polys(rows):
  out = []
  for r in rows:
    yaw = 2 * math.atan2(r[6], r[3])
    c, s = math.cos(yaw), math.sin(yaw)
    pts = [(r[0] + c * a - s * b, r[1] + s * a + c * b)
           for a, b in ((-r[7], -r[8]), (r[7], -r[8]), (r[7], r[8]), (-r[7], r[8]))]
    out.append(Polygon(pts))
  return out


@pytest.mark.parametrize("mode,strips", [("hull", 3), ("hull", 5), ("parts", 3)])
def test_collision_boxes_inside_extent(mode, strips):
  for name in NAMES:
    o = E.get_object(name)
    rows = S.collision_boxes(name, mode, strips)
    assert rows.dtype == np.float32 and rows.shape[1] == 10 and len(rows) <= S.MAX_BOXES
    assert (len(rows) == 0) == (not o.collides), name
    half = np.asarray(o.extent) / 2 + 1e-6
    for r, poly in zip(rows, _box_polys(rows)):
      assert np.linalg.norm(r[3:7]) == pytest.approx(1, abs=1e-6) and (r[7:] > 0).all(), name
      xy = np.asarray(poly.exterior.coords)
      assert (np.abs(xy) <= half[:2]).all(), name
      assert abs(r[2]) + r[9] <= half[2], name


def test_collision_boxes_cover_shapes():
  for name in SPEC_FOOTPRINTS:
    fp = S.footprint(name)[0]
    ious = []
    for strips in (1, 3, 5):
      hull = shapely.union_all(_box_polys(S.collision_boxes(name, "hull", strips)))
      ious.append(hull.intersection(fp.convex_hull).area / hull.union(fp.convex_hull).area)
    assert ious[1] > 0.7 and ious[2] > 0.8, (name, ious)  # diamond is the worst (0.73 / 0.82)
    assert ious[0] <= ious[1] <= ious[2] + 1e-9, (name, ious)
    assert (S.collision_boxes(name, "hull")[:, 3] == 1).all()  # axis aligned
    if S.footprint(name)[1] is None:  # not made of strokes: parts = hull
      assert np.array_equal(S.collision_boxes(name, "parts"), S.collision_boxes(name, "hull"))
      continue
    parts = shapely.union_all(_box_polys(S.collision_boxes(name, "parts")))
    iou = parts.intersection(fp).area / parts.union(fp).area
    assert iou > 0.85, (name, iou)
  v_hull = shapely.union_all(_box_polys(S.collision_boxes("letter V")))
  assert v_hull.contains(Point(0, 0))  # suction at the V's centre grips, as on its convex hull
  assert len(S.collision_boxes("letter A", "parts")) == 3 and len(S.collision_boxes("letter E", "parts")) == 4
  assert len(S.collision_boxes("container")) == 5 and len(S.collision_boxes("frame", "parts")) == 4
  with pytest.raises(ValueError, match="hull, parts"):
    S.collision_boxes("block", "convex")
  with pytest.raises(ValueError, match="strips"):
    S.collision_boxes("ring", "hull", 6)


def test_box_table():
  for mode in S.MODES:
    t, n = S.box_table(mode), S.num_boxes(mode)
    assert t.shape == (len(E.OBJECTS), S.MAX_BOXES, 10) and n.shape == (len(E.OBJECTS),)
    for i, o in enumerate(E.OBJECTS):
      assert np.array_equal(t[i, :n[i]], S.collision_boxes(o.name, mode))
      assert not t[i, n[i]:].any()
  assert S.num_boxes()[E.object_index("line")] == 0


# -------------------------------------------------------------------------------------- textures

@pytest.fixture(scope="module")
def stack():
  return T.texture_stack(64).astype(np.float64)


def test_texture_images_distinct(stack):
  assert stack.shape == (83, 64, 64, 3)
  flat = stack.reshape(len(stack), -1)
  for i in range(len(flat)):
    d = np.abs(flat - flat[i]).mean(1)
    d[i] = np.inf
    j = int(d.argmin())  # nearest: dark red+blue vs dark red+purple polka dot (8.3 of 255)
    differs = (np.abs(stack[i] - stack[j]).max(-1) > 15).mean()
    assert d[j] > 6 and differs > 0.2, (E.TEXTURE_NAMES[i], E.TEXTURE_NAMES[j], d[j], differs)


def test_dark_textures_darker(stack):
  lum = stack.mean((1, 2, 3))
  for i, t in enumerate(E.TEXTURES):
    if t.is_dark:
      j = E.texture_index(E.light_variant(t.name))
      assert lum[i] < lum[j] - 20, t.name


def test_two_colour_patterns_use_their_colours():
  for name in ("red and yellow stripe", "dark green and purple stripe", "blue and purple polka dot",
               "dark red and blue polka dot"):
    img = T.texture_image(name, 128).reshape(-1, 3).astype(int)
    c1, c2 = (np.round(np.asarray(E.get_texture(c).rgb) * 255) for c in E.get_texture(name).colors)
    is1, is2 = (np.abs(img - c).max(1) <= 1 for c in (c1, c2))
    assert (is1 | is2).all(), name
    lo = 0.4 if "stripe" in name else 0.15
    assert lo < is2.mean() < 0.6 and is1.mean() > 0.4, name


def test_single_textures_look_right():
  img = {n: T.texture_image(n, 128).astype(float) / 255 for n in E.SINGLE_TEXTURES}
  mean = {n: v.reshape(-1, 3).mean(0) for n, v in img.items()}
  cb = img["checkerboard"]
  assert len(np.unique(cb.reshape(-1, 3), axis=0)) == 2
  assert np.abs(cb[:-16] - cb[16:]).mean() > 0.8 and np.allclose(cb[:-32], cb[32:])  # 16 px cells
  assert mean["brick"][0] > mean["brick"][1] + 0.15  # red-brown
  assert mean["tiger"][0] > mean["tiger"][1] > mean["tiger"][2] and (img["tiger"].max(-1) < 0.1).mean() > 0.1
  assert mean["magma"].mean() < 0.5 and (img["magma"][..., :2].min(-1) > 0.8).mean() > 0.01  # glow
  gran = img["granite"]
  assert (gran.max(-1) - gran.min(-1)).mean() < 0.12 and gran.std() > 0.1  # grey, speckled
  hues = np.round(np.angle(img["rainbow"] @ np.array([1, np.exp(2j * np.pi / 3), np.exp(4j * np.pi / 3)])), 1)
  assert len(np.unique(hues)) > 40
  assert mean["wooden"][0] > mean["wooden"][1] > mean["wooden"][2]
  dots = img["polka dot"].mean(-1)
  assert 0.1 < (dots < 0.2).mean() < 0.5 and (dots > 0.9).mean() > 0.4


def test_swirl_paisley_colour():
  for c in E.SWIRL_COLORS:
    base = np.asarray(E.get_texture(c).rgb)
    for pattern in ("swirl", "paisley"):
      img = T.texture_image(f"{c} {pattern}", 128).astype(float)
      share = lambda col: (np.abs(img - np.round(np.asarray(col) * 255)).max(-1) <= 2).mean()
      assert share(base) > 0.1, (c, pattern)  # drawn in its own colour, not in the others
      assert all(share(E.get_texture(o).rgb) < 0.01 for o in E.SWIRL_COLORS if o != c), (c, pattern)


def test_texture_api():
  a = T.texture_image("tiger", 64)
  T._image.cache_clear()
  assert np.array_equal(a, T.texture_image("tiger", 64))
  a[:] = 0  # a copy: the cache is not mutated
  assert T.texture_image("tiger", 64).any()
  assert T.texture_rgb("red") == E.get_texture("red").rgb
  assert T.mean_rgb("dark blue") == E.get_texture("dark blue").rgb
  assert np.allclose(T.texture_image("gray", 16)[0, 0], (186, 176, 172))
  with pytest.raises(ValueError, match="dark cyan"):
    T.texture_rgb("granite")
  with pytest.raises(ValueError, match="valid names"):
    T.texture_image("zebra")
  with pytest.raises(ValueError, match="size"):
    T.texture_image("red", 4)


def test_meshes_and_boxes_compile_in_mujoco():
  mujoco = pytest.importorskip("mujoco")
  spec = mujoco.MjSpec()
  body = spec.worldbody.add_body(name="b", pos=[0, 0, 1])
  body.add_freejoint()
  body.mass, body.inertia, body.explicitinertial = 0.1, [1, 1, 1], True
  for i, name in enumerate(NAMES):
    v, f, uv = S.mesh_arrays(name, 0.35 if E.get_object(name).kind == "kit" else 1.0)
    spec.add_mesh(name=f"m{i}", uservert=v.ravel().tolist(), userface=f.ravel().tolist(),
                  usertexcoord=uv.ravel().tolist(), userfacetexcoord=f.ravel().tolist())
    body.add_geom(type=mujoco.mjtGeom.mjGEOM_MESH, meshname=f"m{i}", contype=0, conaffinity=0)
    for r in S.collision_boxes(name):
      body.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, pos=r[:3].tolist(), quat=r[3:7].tolist(),
                    size=r[7:].tolist())
  m = spec.compile()
  assert m.nmesh == len(NAMES) and m.ngeom == len(NAMES) + int(S.num_boxes().sum())
  assert (m.mesh_texcoordnum == m.mesh_vertnum).all()


def test_silhouettes():
  ring, v = S.silhouette("ring", 1000, 160), S.silhouette("letter V", 1000, 160)
  assert ring[80, 80] == 0 and ring[80, 80 + 40] > 0  # hole at the centre, body at r = 40 mm
  assert v[80, 80] == 0 and (v > 0).mean() > 0.05
  cont = S.silhouette("container", 1000, 160)
  assert cont[80, 80] < cont[80, 80 + 74]  # floor drawn darker than the wall top
