"""Render-time layout of the hidden variant geoms (render.collapse_hidden, docs/design.md 5d).

WarpRenderer turns every hidden (alpha 0) visual geom into a point box at its body before the BVH
refit. These tests check that this draws exactly the frames of the parked layout (RGB and
segmentation, on task-sampled and random scenes, both render modes), that it moves nothing but
hidden visual geoms, and that those geoms are visual only (no contacts: physics cannot see them).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimajax import render as R
from vimajax import scene
from vimajax.sample_render import random_layout, stack
from vimajax.world import World, WorldConfig

N = 4
TASKS_USED = ("visual_manipulation", "sweep_without_exceeding")  # suction and spatula scenes


def _task_layout(name, seed):
  from vimajax.tasks import TASKS
  if name not in TASKS:
    pytest.skip(f"task {name} not available")
  t = TASKS[name]
  return jax.jit(t.sample, static_argnums=1)(jax.random.key(seed), t.default_config()).layout


@pytest.fixture(scope="module")
def world():
  return World(WorldConfig(impl="warp", num_envs=N))


@pytest.fixture(scope="module")
def states(world):
  lays = [random_layout(3, num_objects=8), random_layout(4, num_objects=5)]
  lays += [_task_layout(n, 11 + i) for i, n in enumerate(TASKS_USED)]
  return world.batch_reset(stack(lays))


def test_visual_geoms_have_no_contacts(world):
  m, vis = world.m, R.visual_object_geoms(world)
  assert vis.sum() == world.ix.num_slots * (scene.MAX_BOXES + len(scene.MESH_VARIANTS))
  assert (m.geom_contype[vis] == 0).all() and (m.geom_conaffinity[vis] == 0).all()
  assert (m.geom_group[vis] == scene.GROUP_OBJECT).all()
  col = np.asarray(world.ix.col_geom).ravel()
  assert not vis[col].any() and (m.geom_contype[col] != 0).all()


def test_collapse_moves_only_hidden_visual_geoms(world, states):
  vis = jnp.asarray(R.visual_object_geoms(world))
  body = jnp.asarray(world.m.geom_bodyid)

  def one(s):
    rgba = world.env_fields(s.layout, s.held_rel)["geom_rgba"]
    return rgba, R.collapse_hidden(vis, body, rgba, s.data)
  rgba, d = jax.device_get(jax.vmap(one)(states))
  d0 = jax.device_get(states.data)
  hidden = np.asarray(vis)[None] & (rgba[..., 3] == 0)  # [N, ngeom]
  assert hidden.sum(-1).min() > 400  # most variants are hidden in every env
  shown = np.asarray(vis)[None] & ~hidden
  active = np.asarray(states.layout.active).sum(-1)
  assert (shown.sum(-1) >= active).all()  # every active slot shows at least one geom
  bxpos = np.take_along_axis(d0.xpos, np.broadcast_to(np.asarray(body)[None, :, None],
                                                      hidden.shape + (3,)), 1)
  np.testing.assert_array_equal(d.geom_xpos[hidden], bxpos[hidden])
  assert (d.geom_xmat[hidden] == 0).all()
  np.testing.assert_array_equal(d.geom_xpos[~hidden], d0.geom_xpos[~hidden])
  np.testing.assert_array_equal(d.geom_xmat[~hidden], d0.geom_xmat[~hidden])
  for k in ("qpos", "qvel", "xpos", "xquat"):  # nothing else in Data changes
    np.testing.assert_array_equal(getattr(d, k), getattr(d0, k))


@pytest.mark.parametrize("mode", ["obs", "object"])
def test_frames_identical_to_parked_layout(world, states, mode, monkeypatch):
  new = R.WarpRenderer(world, N)
  got = jax.device_get(jax.jit(lambda s: new.render(s, mode))(states))
  old = R.WarpRenderer(world, N)
  monkeypatch.setattr(R, "collapse_hidden", lambda vis, body, rgba, d: d)  # hidden stay parked
  ref = jax.device_get(jax.jit(lambda s: old.render(s, mode))(states))
  for cam in R.CAMERAS:
    np.testing.assert_array_equal(got["rgb"][cam], ref["rgb"][cam])
    np.testing.assert_array_equal(got["segm"][cam], ref["segm"][cam])
    objs = np.unique(got["segm"][cam])
    assert len(objs) >= 3, objs  # objects are drawn
  del new, old
