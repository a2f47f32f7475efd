"""Pick-place and push in MJX physics: carried to the commanded pose, pushed along the segment,
out-of-bounds actions clipped, NaN actions / NaN physics flagged without spreading.

One compiled batch per primitive (module fixtures); a small world (3 object slots) keeps the
MJX compile short on the CPU.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimajax import layout as L
from vimajax import primitives as P
from vimajax import world as W
from vimajax.assets import encyclopedia as E

NUM_SLOTS = 3
POS_TOL, YAW_TOL = 0.01, np.deg2rad(5.0)  # issue 3 acceptance


def _type(name):
  return next(i for i, o in enumerate(E.OBJECTS) if o.name == name)


def _layout(objs, ee=L.SUCTION):
  lay = L.Layout.empty(NUM_SLOTS)
  for i, (name, size, xy, yaw) in enumerate(objs):
    t = _type(name)
    lay = lay.replace(
        obj_type=lay.obj_type.at[i].set(t), size=lay.size.at[i].set(jnp.array(size)),
        pos=lay.pos.at[i].set(jnp.array([xy[0], xy[1], size[2] / 2])),
        yaw=lay.yaw.at[i].set(yaw), active=lay.active.at[i].set(True),
        fixed=lay.fixed.at[i].set(not E.OBJECTS[t].movable))
  return lay.replace(ee=jnp.asarray(ee, jnp.int32))


def _yaw_quat(yaw):  # VIMA (x, y, z, w)
  return np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)], np.float32)


def _action(p0, yaw0, p1, yaw1):
  return dict(pose0_position=np.array(p0, np.float32), pose0_rotation=_yaw_quat(yaw0),
              pose1_position=np.array(p1, np.float32), pose1_rotation=_yaw_quat(yaw1))


def _stack(items):
  return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *items)


def _yaw_of(quat_wxyz):
  w, x, y, z = quat_wxyz
  return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _angle_diff(a, b, symmetry):
  d = (a - b) % symmetry if symmetry > 0 else 0.0
  return min(d, symmetry - d) if symmetry > 0 else 0.0


@pytest.fixture(scope="module")
def world():
  w = W.World(W.WorldConfig(num_slots=NUM_SLOTS))
  ipos = np.asarray(w.m.body_ipos)[w.ix.slot_body]
  if np.abs(ipos).max() > 0:
    # TODO(world): scene.py compiles the slot bodies with body_ipos = body_pos (e.g. (10, 10, 1)),
    # so gravity acts metres from the object frame and a released object tips and skates away.
    # Remove this once scene.py sets ipos = 0 explicitly.
    w.m.body_ipos[w.ix.slot_body] = 0.0
    w.mx = w.mx.replace(body_ipos=jnp.asarray(w.m.body_ipos, w.mx.body_ipos.dtype))
  return w


# (object, size, spawn xy, spawn yaw, pick xy, yaw0, place xy, yaw1)
PICKS = [
    ("block", (0.07, 0.07, 0.07), (0.5, -0.2), 0.3, (0.5, -0.2), 0.3, (0.4, 0.25), 1.2),
    ("letter A", (0.0898, 0.1025, 0.0327), (0.62, 0.15), 0.0, (0.62, 0.15), 0.0, (0.35, -0.3), -1.0),
    ("shorter block", (0.07, 0.07, 0.03), (0.35, 0.0), -0.5, (0.35, 0.0), 0.0, (0.65, -0.1), 2.5),
]


@pytest.fixture(scope="module")
def pick_batch(world):
  """Runs one batch: the PICKS, an out-of-bounds place, a NaN action, and an env with NaN physics."""
  layouts, actions = [], []
  for name, size, xy, yaw, p0, y0, p1, y1 in PICKS:
    layouts.append(_layout([(name, size, xy, yaw)]))
    actions.append(_action(p0, y0, p1, y1))
  layouts.append(_layout([("block", (0.07, 0.07, 0.07), (0.55, 0.0), 0.0)]))
  actions.append(_action((0.55, 0.0), 0.0, (0.1, 0.9), 0.0))  # place clipped to (0.25, 0.5)
  layouts.append(_layout([("block", (0.07, 0.07, 0.07), (0.55, 0.0), 0.0)]))
  nan = _action((0.55, 0.0), 0.0, (0.4, 0.2), 0.0)
  nan["pose1_position"] = np.array([np.nan, 0.2], np.float32)
  actions.append(nan)
  layouts.append(_layout([("block", (0.07, 0.07, 0.07), (0.55, 0.0), 0.0)]))
  actions.append(_action((0.55, 0.0), 0.0, (0.4, 0.2), 0.0))
  lay = _stack(layouts)
  state = world.batch_reset(lay)
  # The last env's physics is broken: NaN velocities.
  qvel = state.data.qvel.at[-1].set(jnp.nan)
  state = state.replace(data=state.data.replace(qvel=qvel))
  act = _stack([{k: jnp.asarray(v) for k, v in a.items()} for a in actions])
  run = jax.jit(jax.vmap(lambda s, a: P.pick_place(world, s, a)))
  out, info = run(state, act)
  return state, out, jax.device_get(info), world.object_poses


@pytest.mark.slow  # MJX compile: 3-10 min on the shared 2-core CPU (seconds once cached)
def test_pick_place_carries_objects_to_the_commanded_pose(world, pick_batch):
  _, out, info, _ = pick_batch
  pos, quat = jax.vmap(world.object_poses)(out)
  pos, quat = np.asarray(pos), np.asarray(quat)
  for i, (name, size, xy, yaw, p0, y0, p1, y1) in enumerate(PICKS):
    assert bool(info.grasped[i]) and not bool(info.failed[i]), (name, info)
    assert bool(info.settled[i])
    target_xy = np.array(xy) + np.array(p1) - np.array(p0)
    target_yaw = yaw + y1 - y0
    err_pos = np.linalg.norm(pos[i, 0, :2] - target_xy)
    sym = E.OBJECTS[_type(name)].symmetry
    err_yaw = _angle_diff(_yaw_of(quat[i, 0]), target_yaw, sym if sym > 0 else 2 * np.pi)
    print(f"\n{name}: {int(info.steps[i])} steps, {err_pos * 1000:.1f} mm, "
          f"{np.degrees(err_yaw):.2f} deg")
    assert err_pos < POS_TOL and err_yaw < YAW_TOL
    assert abs(pos[i, 0, 2] - size[2] / 2) < 0.01  # resting on the table, not tipped over
    assert int(info.steps[i]) <= P.PrimitiveConfig().max_steps


@pytest.mark.slow  # MJX compile: 3-10 min on the shared 2-core CPU (seconds once cached)
def test_out_of_bounds_action_is_clipped(world, pick_batch):
  _, out, info, _ = pick_batch
  pos, _ = world.object_poses(jax.tree_util.tree_map(lambda x: x[3], out))
  assert bool(info.grasped[3]) and not bool(info.failed[3])
  np.testing.assert_allclose(np.asarray(pos[0, :2]), [0.25, 0.5], atol=POS_TOL)


@pytest.mark.slow  # MJX compile: 3-10 min on the shared 2-core CPU (seconds once cached)
def test_nan_action_fails_without_moving(world, pick_batch):
  state, out, info, _ = pick_batch
  assert bool(info.failed[4]) and int(info.steps[4]) == 0
  np.testing.assert_array_equal(np.asarray(out.data.qpos[4]), np.asarray(state.data.qpos[4]))


@pytest.mark.slow  # MJX compile: 3-10 min on the shared 2-core CPU (seconds once cached)
def test_nan_physics_is_flagged_and_reset_without_spreading(world, pick_batch):
  state, out, info, _ = pick_batch
  assert bool(info.failed[5])
  assert np.all(np.isfinite(np.asarray(out.data.qpos))) and np.all(np.isfinite(np.asarray(out.data.qvel)))
  pos, _ = world.object_poses(jax.tree_util.tree_map(lambda x: x[5], out))
  np.testing.assert_allclose(np.asarray(pos[0]), [0.55, 0.0, 0.035], atol=1e-3)  # reset layout


def test_action_validation_names_the_keys():
  with pytest.raises(KeyError, match="pose0_position"):
    P.clip_action({"pose1_position": np.zeros(2)})


@pytest.mark.slow  # MJX compile: 3-10 min on the shared 2-core CPU (seconds once cached)
def test_push_moves_a_small_block_along_the_segment(world):
  size = (0.03, 0.03, 0.03)
  lay = _stack([_layout([("small block", size, (0.5, 0.0), 0.0)], ee=L.SPATULA),
                _layout([("small block", size, (0.45, 0.2), 0.0)], ee=L.SPATULA)])
  acts = _stack([{k: jnp.asarray(v) for k, v in _action((0.45, 0.0), 0.0, (0.65, 0.0), 0.0).items()},
                 {k: jnp.asarray(v) for k, v in
                  _action((0.45, 0.14), 1.0, (0.45, 0.40), 0.0).items()}])
  state = world.batch_reset(lay)
  out, info = jax.jit(jax.vmap(lambda s, a: P.push(world, s, a)))(state, acts)
  info = jax.device_get(info)
  pos, _ = jax.vmap(world.object_poses)(out)
  pos = np.asarray(pos)[:, 0]
  print(f"\npush: steps {info.steps}, final {pos[:, :2]}")
  assert not np.any(info.failed) and np.all(info.settled)
  # Along +x: the blade stops 5 cm short of 0.65 (front face at 0.6025); the 1 g block ends ahead
  # of it, not flung past the commanded end by more than 2 cm.
  assert 0.6025 + 0.015 - 0.005 < pos[0, 0] < 0.65 + 0.02 and abs(pos[0, 1]) < 0.01
  # Along +y (the given quaternions are ignored: the blade turns to face +y).
  assert 0.35 + 0.015 - 0.005 < pos[1, 1] < 0.40 + 0.02 and abs(pos[1, 0] - 0.45) < 0.01
