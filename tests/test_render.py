"""CPU renderer: camera mapping (spec 2.2), colours, seg ids, every type/texture, determinism."""
import gc

import numpy as np
import jax
import jax.numpy as jnp
import mujoco
import pytest

from vimajax import layout as L
from vimajax import render as R
from vimajax.assets import encyclopedia as E
from vimajax.sample_render import random_layout, stack
from vimajax.world import World, WorldConfig

MAP_TOL_PX = 1.0  # centroid vs spec 2.2 projection


@pytest.fixture(scope="module")
def world():
  return World(WorldConfig())


@pytest.fixture(scope="module")
def renderer(world):
  r = R.CpuRenderer(world)
  yield r
  r.close()


def _layout(entries, num_slots=L.MAX_OBJECTS):
  """entries: list of (type name, texture name, (x, y), yaw)."""
  lay = jax.device_get(L.Layout.empty(num_slots))
  f = {k: np.array(getattr(lay, k)) for k in ("obj_type", "size", "texture", "pos", "yaw",
                                              "fixed", "active")}
  for i, (name, tex, xy, yaw) in enumerate(entries):
    o = E.get_object(name)
    ext = np.array(E.geometry_size(name, o.size_high))
    f["obj_type"][i], f["size"][i], f["texture"][i] = E.object_index(name), ext, E.texture_index(tex)
    f["pos"][i], f["yaw"][i] = (xy[0], xy[1], ext[2] / 2), yaw
    f["fixed"][i], f["active"][i] = not o.movable, True
  return L.Layout(**{k: jnp.asarray(v) for k, v in f.items()}, ee=jnp.asarray(L.SUCTION))


def _centroid(mask):
  r, c = np.nonzero(mask)
  return r.mean() + 0.5, c.mean() + 0.5  # pixel centres at +0.5


def test_camera_mapping_matches_spec(renderer):
  pts = [(0.3, -0.4), (0.7, 0.4), (0.5, 0.0), (0.62, -0.15), (0.28, 0.33), (0.45, 0.2)]
  lay = _layout([("small block", "red", p, 0.0) for p in pts])
  out = renderer.render_one(lay)
  h = E.get_object("small block").extent[2] / 2
  for i, (x, y) in enumerate(pts):
    sid = L.SEG_FIRST_OBJECT + i
    r, c = _centroid(out["segm"]["top"] == sid)
    assert abs(r - (64 + 250.98 * (x - 0.5))) < MAP_TOL_PX
    assert abs(c - (128 + 250.98 * y)) < MAP_TOL_PX
    r, c = _centroid(out["segm"]["front"] == sid)
    assert abs(r - (64 + 177.78 * ((x - 0.41) - h))) < MAP_TOL_PX
    assert abs(c - (128 + 251.41 * y)) < MAP_TOL_PX


def test_background_colours_and_table_extent(renderer):
  out = renderer.render_one(_layout([]))
  top, front = out["rgb"]["top"], out["rgb"]["front"]
  np.testing.assert_allclose(top[64, 128], (47, 47, 47), atol=1)
  np.testing.assert_allclose(front[10, 128], (239, 239, 239), atol=1)
  seg = out["segm"]["front"][:, 128]
  rows = np.nonzero(seg == L.SEG_TABLE)[0]
  assert abs(rows[0] - 35.6) <= 1.0 and abs(rows[-1] + 1 - 124.5) <= 1.0  # spec 2.2
  assert set(np.unique(out["segm"]["top"])) <= {L.SEG_PLANE, L.SEG_TABLE}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_seg_ids_match_slots_and_arm_hidden(renderer, seed):
  lay = random_layout(seed, num_objects=6)
  out = renderer.render_one(lay)
  active = np.nonzero(np.asarray(lay.active))[0]
  for cam in ("top", "front"):
    ids = set(np.unique(out["segm"][cam]).tolist())
    assert L.SEG_ROBOT not in ids and L.SEG_EMPTY not in ids
    assert ids - {L.SEG_PLANE, L.SEG_TABLE} <= {L.SEG_FIRST_OBJECT + int(i) for i in active}
  for i in active:  # every object placed in the workspace is visible from the top
    x, y = np.asarray(lay.pos)[i, :2]
    r, c = _centroid(out["segm"]["top"] == L.SEG_FIRST_OBJECT + i)
    assert np.hypot(r - (64 + 250.98 * (x - 0.5)), c - (128 + 250.98 * y)) < 0.12 * 250.98


def test_every_object_type_renders(renderer):
  for t, o in enumerate(E.OBJECTS):
    lay = R.object_layout(t, E.geometry_size(o.name, o.size_high), E.texture_index("red"))
    out = renderer.render_one(lay, mode="object")
    for cam in ("top", "front"):
      mask = out["segm"][cam] == L.SEG_FIRST_OBJECT
      assert mask.sum() > 20, (o.name, cam)
      assert set(np.unique(out["segm"][cam]).tolist()) == {L.SEG_FIRST_OBJECT, L.SEG_EMPTY}
      assert (out["rgb"][cam][~mask] == 255).all()  # white background, no plane/table
    r, c = _centroid(out["segm"]["top"] == L.SEG_FIRST_OBJECT)
    assert abs(c - 128) < 20 and abs(r - 64) < 20, o.name


def test_every_texture_renders_distinctly(renderer):
  """Plain colours exact; image textures patterned; all 83 pairwise distinct."""
  block = E.object_index("block")
  means = []
  for k, tex in enumerate(E.TEXTURES):
    lay = R.object_layout(block, (0.2, 0.2, 0.02), k)  # large flat block: mostly top face
    out = renderer.render_one(lay, mode="object")
    mask = out["segm"]["top"] == L.SEG_FIRST_OBJECT
    px = out["rgb"]["top"][mask].astype(float)
    assert mask.sum() > 1000, tex.name
    if tex.kind == "color":  # lit so that up-facing faces show the exact RGB
      np.testing.assert_allclose(np.median(px, 0), np.asarray(tex.rgb) * 255, atol=2.0)
    else:
      assert px.std(0).max() > 2.0, tex.name  # a pattern (plastic is the faintest), not flat
    means.append(np.concatenate([px.mean(0), px.std(0)]))
  means = np.array(means)
  d = np.linalg.norm(means[:, None] - means[None], axis=-1) + np.eye(len(means)) * 1e3
  assert d.min() > 1.0  # no two textures render alike


def test_same_layout_identical_images(world, renderer):
  lays = stack([random_layout(5), random_layout(6)])
  a = renderer.render(lays)
  with R.CpuRenderer(world) as other:
    renderer.render_one(random_layout(7))  # state must not leak between calls
    b = renderer.render(lays)
    c = other.render(lays)
  for k in ("rgb", "segm"):
    for cam in R.CAMERAS:
      assert a[k][cam].shape == ((2, 128, 256, 3) if k == "rgb" else (2, 128, 256))
      assert a[k][cam].dtype == np.uint8
      np.testing.assert_array_equal(a[k][cam], b[k][cam])
      np.testing.assert_array_equal(a[k][cam], c[k][cam])
  assert not np.array_equal(a["rgb"]["top"][0], a["rgb"]["top"][1])


def test_another_renderer_closed_after_ours_rendered_leaves_ours_intact(world, renderer):
  """mujoco's Renderer.close frees its GL objects in whatever context is current: ours, if ours
  stayed current after rendering (vimajax.gl_guard)."""
  lay = random_layout(3)
  ref = renderer.render_one(lay)
  other = mujoco.Renderer(world.m, 8, 8)  # a renderer that is not ours, closed after ours drew
  renderer.render_one(random_layout(4))
  other.close()
  got = renderer.render_one(lay)
  for k in ("rgb", "segm"):
    for cam in R.CAMERAS:
      np.testing.assert_array_equal(got[k][cam], ref[k][cam])


def test_a_renderer_collected_mid_render_leaves_the_images_intact(world, renderer, monkeypatch):
  """A garbage Renderer (in a reference cycle) collected between render()'s make_current and its
  readPixels un-currented our context (mujoco's EGL free ends with eglReleaseThread) and freed
  its objects in ours: the image was left unread, i.e. whatever np.empty returned (a CI flake:
  mujoco's segmentation lookup 'index out of bounds'). Here such garbage is dropped right after
  every make_current, with collections at every tracked allocation."""
  lay = random_layout(3)
  ref = renderer.render_one(lay)
  gl = renderer._r._gl_context
  make_current, dropped = gl.make_current, []

  def make_current_then_drop_a_renderer_cycle():
    make_current()
    cycle = {"renderer": mujoco.Renderer(world.m, 8, 8)}
    cycle["self"] = cycle
    make_current()  # a new Renderer makes its own context current
    del cycle
    dropped.append(1)
  monkeypatch.setattr(gl, "make_current", make_current_then_drop_a_renderer_cycle)
  renderer.render_one(random_layout(4))  # what a stale buffer would hold: another layout's images
  old = gc.get_threshold()
  gc.set_threshold(1)  # the next tracked allocation collects
  try:
    got = renderer.render_one(lay)
  finally:
    gc.set_threshold(*old)
  assert len(dropped) >= 8  # 2 layouts x 2 cameras x (rgb, segm)
  for k in ("rgb", "segm"):
    for cam in R.CAMERAS:
      np.testing.assert_array_equal(got[k][cam], ref[k][cam])


def test_bad_mode_and_warp_without_warp_impl(world, renderer):
  with pytest.raises(R.RenderError, match="valid: obs, scene, object"):
    renderer.render_one(random_layout(0), mode="depth")
  with pytest.raises(R.RenderError, match="impl='warp'"):
    R.WarpRenderer(world, num_envs=2)


SEG_AGREE = 0.995  # fraction of pixels with the same segmentation id, warp vs CPU (EGL)
RGB_MAD = 6.0  # mean |warp - cpu| over RGB pixels, of 255 (the shading models differ slightly)


@pytest.mark.parametrize("mode", ["obs", "object"])
def test_warp_renderer_matches_cpu_renderer(mode):
  """MJX-Warp's batch renderer (its kernels also run on the CPU) against MuJoCo's OpenGL one on
  the same heterogeneous states: the same segmentation, nearly the same colours."""
  n = 3
  world = _warp_world(n)
  states = world.batch_reset(stack([random_layout(20 + i, num_objects=4 + i) for i in range(n)]))
  wr = R.WarpRenderer(world, num_envs=n)
  render = jax.jit(lambda s: wr.render(s, mode))
  got = jax.device_get(render(states))
  again = jax.device_get(render(states))
  with R.CpuRenderer(world) as cpu:
    ref = cpu.render(states, mode)
  for cam in R.CAMERAS:
    assert got["rgb"][cam].shape == (n, 128, 256, 3) and got["rgb"][cam].dtype == np.uint8
    assert got["segm"][cam].shape == (n, 128, 256) and got["segm"][cam].dtype == np.uint8
    np.testing.assert_array_equal(got["rgb"][cam], again["rgb"][cam])
    agree = (got["segm"][cam] == ref["segm"][cam]).mean()
    assert agree >= SEG_AGREE, (cam, agree)
    mad = np.abs(got["rgb"][cam].astype(float) - ref["rgb"][cam]).mean()
    assert mad <= RGB_MAD, (cam, mad)
    objs = set(np.unique(got["segm"][cam]).tolist()) - {L.SEG_PLANE, L.SEG_TABLE, L.SEG_EMPTY}
    assert len(objs) >= 4  # objects are drawn, not only the table


_WARP = {}


def _warp_world(n):
  if n not in _WARP:
    _WARP[n] = World(WorldConfig(impl="warp", num_envs=n))
  return _WARP[n]
