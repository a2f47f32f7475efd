"""Pick-place and push in MJX physics: carried to the commanded pose per object type, pushed along
the segment, out-of-bounds actions clipped, NaN actions / NaN physics flagged without spreading.

The default tests run the batched primitive (`batch_run`) on MJX-Warp, which runs on this CPU and
compiles in ~15 s (MJX-JAX takes minutes: its variant is marked slow). One batch per primitive
(module fixtures); a small world (3 object slots).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimajax import kinematics as kin
from vimajax import layout as L
from vimajax import primitives as P
from vimajax import world as W
from vimajax.assets import encyclopedia as E

NUM_SLOTS = 3
POS_TOL, YAW_TOL = 0.01, np.deg2rad(5.0)  # issue 3 acceptance


def _type(name):
  return next(i for i, o in enumerate(E.OBJECTS) if o.name == name)


def _size(name):
  o = E.OBJECTS[_type(name)]
  return tuple(o.size_high if o.size_follows_sample else o.extent)


def _layout(objs, ee=L.SUCTION):
  lay = L.Layout.empty(NUM_SLOTS)
  for i, (name, xy, yaw) in enumerate(objs):
    t, size = _type(name), _size(name)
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
  return jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *items)


def _yaw_of(quat_wxyz):
  w, x, y, z = quat_wxyz
  return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _angle_diff(a, b, symmetry):
  """Folded yaw difference; symmetry 0 ignores rotation (spec §6)."""
  if symmetry <= 0:
    return 0.0
  d = (a - b) % symmetry
  return min(d, symmetry - d)


# (object, spawn xy, spawn yaw, place xy, tool yaw at pick, tool yaw at place): picked at the
# object's centre; large turns, far corners, letters, small and flat blocks.
PICKS = [
    ("block", (0.5, -0.2), 0.3, (0.4, 0.25), 0.3, 1.2),
    ("letter A", (0.62, 0.15), 0.0, (0.35, -0.3), 0.0, -2.8),
    ("shorter block", (0.35, 0.0), -0.5, (0.65, -0.1), 0.0, 2.5),
    ("small block", (0.45, 0.3), 0.0, (0.7, -0.35), 1.0, -1.0),
    ("letter G", (0.68, -0.3), 1.0, (0.32, 0.35), 0.0, 3.0),
    ("L-shaped block", (0.4, -0.35), -2.0, (0.6, 0.1), 0.5, -0.7),
    ("heart", (0.55, 0.05), 0.7, (0.45, -0.15), 0.0, 1.5),
]
N = len(PICKS) + 3  # + out-of-bounds place, NaN action, NaN physics


@pytest.fixture(scope="module")
def world():
  return W.World(W.WorldConfig(impl="warp", num_slots=NUM_SLOTS, num_envs=N))


def _pick_inputs():
  layouts, actions = [], []
  for name, xy, yaw, p1, y0, y1 in PICKS:
    layouts.append(_layout([(name, xy, yaw)]))
    actions.append(_action(xy, y0, p1, y1))
  block = [("block", (0.55, 0.0), 0.0)]
  layouts.append(_layout(block))
  actions.append(_action((0.55, 0.0), 0.0, (0.1, 0.9), 0.0))  # place clipped to (0.25, 0.5)
  layouts.append(_layout(block))
  nan = _action((0.55, 0.0), 0.0, (0.4, 0.2), 0.0)
  nan["pose1_position"] = np.array([np.nan, 0.2], np.float32)
  actions.append(nan)
  layouts.append(_layout(block))
  actions.append(_action((0.55, 0.0), 0.0, (0.4, 0.2), 0.0))
  return _stack(layouts), _stack(actions)


@pytest.fixture(scope="module")
def pick_batch(world):
  """One batch: the PICKS, an out-of-bounds place, a NaN action, an env with NaN physics."""
  lay, act = _pick_inputs()
  state = world.batch_reset(lay)
  qvel = state.data.qvel.at[-1].set(jnp.nan)  # the last env's physics is broken
  state = state.replace(data=state.data.replace(qvel=qvel))
  out, info = jax.jit(lambda s, a: P.batch_run(world, s, a, "pick_place"))(state, act)
  pos, quat = jax.jit(jax.vmap(world.object_poses))(out)
  return state, out, jax.device_get(info), np.asarray(pos), np.asarray(quat)


def _check_picks(info, pos, quat):
  for i, (name, xy, yaw, p1, y0, y1) in enumerate(PICKS):
    assert bool(info.grasped[i]) and not bool(info.failed[i]), (name, info)
    assert bool(info.settled[i]), name
    err_pos = np.linalg.norm(pos[i, 0, :2] - np.array(p1))
    sym = E.OBJECTS[_type(name)].symmetry
    err_yaw = _angle_diff(_yaw_of(quat[i, 0]), yaw + y1 - y0, sym)
    print(f"\n{name}: {int(info.steps[i])} steps, {err_pos * 1000:.1f} mm, "
          f"{np.degrees(err_yaw):.2f} deg")
    assert err_pos < POS_TOL and err_yaw < YAW_TOL, name
    assert abs(pos[i, 0, 2] - _size(name)[2] / 2) < 0.005, name  # on the table, upright
    assert int(info.steps[i]) <= 200, name  # issue 3 step budget


def test_pick_place_carries_each_type_to_the_commanded_pose(pick_batch):
  _, _, info, pos, quat = pick_batch
  _check_picks(info, pos, quat)


def test_pick_place_ends_with_its_joint_reference_at_the_tip(world, pick_batch):
  """As the push's: the last ctrl is where the next primitive's blend starts; it must be the pose
  the arm stands in, free of the lift's braking feed-forward (which left it 1.5-2.4 cm low)."""
  _, out, _, _, _ = pick_batch
  ctrl_tip, _ = jax.jit(jax.vmap(kin.fk_tool_tip))(out.data.ctrl)
  tip = jax.jit(jax.vmap(lambda s: world.tool_tip_pose(s)[0]))(out)
  gap = np.abs(np.asarray(ctrl_tip)[:len(PICKS), 2] - np.asarray(tip)[:len(PICKS), 2])
  assert np.all(gap < 0.004), gap


def test_out_of_bounds_action_is_clipped(pick_batch):
  _, _, info, pos, _ = pick_batch
  i = len(PICKS)
  assert bool(info.grasped[i]) and not bool(info.failed[i])
  np.testing.assert_allclose(pos[i, 0, :2], [0.25, 0.5], atol=POS_TOL)


def test_nan_action_fails_without_moving(pick_batch):
  state, out, info, _, _ = pick_batch
  i = len(PICKS) + 1
  assert bool(info.failed[i]) and int(info.steps[i]) == 0
  np.testing.assert_array_equal(np.asarray(out.data.qpos[i]), np.asarray(state.data.qpos[i]))


def test_nan_physics_is_flagged_and_reset_without_spreading(pick_batch):
  _, out, info, pos, _ = pick_batch
  i = len(PICKS) + 2
  assert bool(info.failed[i])
  assert np.all(np.isfinite(np.asarray(out.data.qpos)))
  assert np.all(np.isfinite(np.asarray(out.data.qvel)))
  np.testing.assert_allclose(pos[i, 0], [0.55, 0.0, 0.035], atol=1e-3)  # its layout again
  assert not np.any(info.failed[:len(PICKS)])  # the others finished


def test_batch_contacts_match_the_per_env_query(world, pick_batch):
  _, out, _, _, _ = pick_batch
  got = np.asarray(jax.jit(lambda s: P.batch_contacts(world, s))(out))
  one = jax.jit(world.contacts)  # per env, outside vmap
  want = np.stack([np.asarray(one(jax.tree.map(lambda x, i=i: x[i] if np.ndim(x) and
                                               x.shape[0] == len(got) else x, out)))
                   for i in range(len(got))])
  assert want[:, 0, 2].sum() >= len(PICKS)  # objects resting on the ground
  np.testing.assert_array_equal(got, want)


def test_blend_budget_shortens_only_long_pairs():
  """Plan level: pairs of blends within `blend_budget` keep their steps; a longer pair shrinks to
  the budget, each blend keeping at least `min_blend_steps`."""
  from vimajax.motion import _budget_blends
  cfg = P.PrimitiveConfig()
  lo, budget = cfg.min_blend_steps, cfg.blend_budget
  for b0, b1 in ((20, 20), (40, 70), (30, 50)):
    assert tuple(float(x) for x in _budget_blends(cfg, b0, b1)) == (b0, b1)
  for b0, b1 in ((68, 81), (77, 76), (20, 133)):
    n0, n1 = (float(x) for x in _budget_blends(cfg, jnp.float32(b0), jnp.float32(b1)))
    assert lo <= n0 <= b0 and lo <= n1 <= b1 and n0 + n1 <= budget, (b0, b1, n0, n1)
  assert P.step_limit(cfg, P.PICK) == cfg.max_steps == 200  # issue 3 step budget
  assert P.step_limit(cfg, P.PUSH) == cfg.push_max_steps


def test_long_move_with_big_turn_ends_within_the_step_budget(world):
  """The slowest of 21,000 benchmark trials (benchmarks/primitives.py, seed 0, flower 741: from
  the far corner, 47 cm, a 4.4 rad turn): its blends of 68 + 81 steps took it to 228 steps
  before the blend budget and the wait deadlines. Placed within tolerance, in <= 200 steps."""
  y0, y1, p1 = 2.844, -1.606, (0.3608, -0.0476)
  lay = _stack([_layout([("flower", (0.6943, -0.3766), 0.0)])])
  act = _stack([_action((0.6943, -0.3766), y0, p1, y1)])
  out, info = jax.jit(lambda s, a: P.batch_run(world, s, a, "pick_place"))(world.batch_reset(lay),
                                                                            act)
  pos, quat = jax.jit(jax.vmap(world.object_poses))(out)
  info, pos, quat = jax.device_get(info), np.asarray(pos), np.asarray(quat)
  err_pos = np.linalg.norm(pos[0, 0, :2] - np.array(p1))
  err_yaw = _angle_diff(_yaw_of(quat[0, 0]), y1 - y0, E.OBJECTS[_type("flower")].symmetry)
  print(f"\nflower long move: {int(info.steps[0])} steps, {err_pos * 1000:.1f} mm, "
        f"{np.degrees(err_yaw):.2f} deg")
  assert bool(info.grasped[0]) and not bool(info.failed[0])
  assert err_pos < POS_TOL and err_yaw < YAW_TOL
  assert int(info.steps[0]) <= 200


def test_unknown_primitive_and_bad_action_name_the_choices(world):
  with pytest.raises(KeyError, match="pose0_position"):
    P.clip_action({"pose1_position": np.zeros(2)})
  with pytest.raises(ValueError, match="pick_place, push"):
    P.batch_run(world, None, None, "grasp")
  with pytest.raises(ValueError, match="while, scan"):
    P.run(world, None, None, "push", loop="for")


# (spawn xy, spawn yaw, push start, push end): the small block sits on the segment; the blade
# stops 5 cm short of the end, so the block (1.5 cm half size) ends about 3.25 cm short of it.
# Pushes of 20-36 cm along the axes and obliquely (16-45 deg to the world axes), the block face-on
# to the blade or turned up to ~40 deg (it turns face-on against the blade). A block more than
# ~30 deg off on a 36 cm push can still be turned 1.6 cm off the line: not in this set.
PUSHES = [
    ((0.5, 0.0), 0.0, (0.45, 0.0), (0.65, 0.0)),
    ((0.45, 0.2), 0.0, (0.45, 0.14), (0.45, 0.40)),
    ((0.6, -0.25), 0.0, (0.65, -0.25), (0.4, -0.25)),
    ((0.6, -0.1), np.pi / 4, (0.65, -0.05), (0.4, -0.3)),  # oblique: see test_push_oblique
    ((0.3984, 0.2887), -0.2857, (0.36, 0.3), (0.7, 0.2)),  # oblique, 16 deg
    ((0.5, 0.1), 0.3, (0.45, 0.05), (0.7, 0.3)),  # oblique, block 28 deg off the blade
    ((0.4, -0.1), 0.0, (0.35, -0.1), (0.67, -0.1)),
    ((0.55, 0.25), 0.2, (0.6, 0.3), (0.4, 0.05)),  # oblique, block 40 deg off
    ((0.5, -0.35), 0.0, (0.5, -0.4), (0.5, -0.1)),  # along y at the table's edge
    ((0.45, 0.0), 1.0, (0.42, -0.03), (0.62, 0.12)),  # oblique, block 20 deg off
]
OBLIQUE = (3, 4, 5, 7, 9)  # PUSHES indices not along a world axis
assert len(PUSHES) == N


@pytest.fixture(scope="module")
def push_batch(world):
  lay = _stack([_layout([("small block", xy, yaw)], ee=L.SPATULA) for xy, yaw, _, _ in PUSHES])
  act = _stack([_action(p0, 1.0, p1, 0.0) for _, _, p0, p1 in PUSHES])  # quaternions are ignored
  state = world.batch_reset(lay)
  out, info = jax.jit(lambda s, a: P.batch_run(world, s, a, "push"))(state, act)
  pos, _ = jax.jit(jax.vmap(world.object_poses))(out)
  ctrl_tip, _ = jax.jit(jax.vmap(kin.fk_tool_tip))(out.data.ctrl)
  return jax.device_get(info), np.asarray(pos)[:, 0], np.asarray(ctrl_tip)


def _push_ok(info, pos, i):
  _, _, p0, p1 = PUSHES[i]
  p0, p1 = np.array(p0), np.array(p1)
  d = (p1 - p0) / np.linalg.norm(p1 - p0)
  rel = pos[i, :2] - p1
  along, across = rel @ d, rel[0] * d[1] - rel[1] * d[0]
  print(f"push {i}: {np.linalg.norm(p1 - p0) * 100:.0f} cm, {int(info.steps[i])} steps, "
        f"{along * 100:.1f} cm along the end, {across * 100:.1f} cm aside")
  # Ahead of the stopped blade (front face 4.75 cm short of p1, block half size 1.5 cm), not
  # flung past the commanded end by more than 1 cm, on the line within 1 cm, and settled.
  return (-0.0325 - 0.005 < along < 0.01 and abs(across) < 0.01 and not info.failed[i]
          and info.settled[i])


def test_push_moves_a_small_block_along_the_segment(push_batch):
  info, pos, _ = push_batch
  bad = [i for i in range(N) if i not in OBLIQUE and not _push_ok(info, pos, i)]
  assert not bad, bad


def test_push_oblique(push_batch):
  """Needs isotropic friction: with the pyramidal cones the scene had before (mjcf/scene.xml),
  ground friction pulled the block towards a world axis, 1.8-2.9 cm off a 16 deg line."""
  info, pos, _ = push_batch
  bad = [i for i in OBLIQUE if not _push_ok(info, pos, i)]
  assert not bad, bad


def test_push_within_the_step_budget(push_batch):
  info, _, _ = push_batch
  assert np.all(info.steps <= 200), info.steps  # issue 3 step budget


def test_push_ends_with_its_joint_reference_at_the_retreat_height(push_batch):
  """The push's last ctrl is where the next primitive's approach blend starts (its q_start): it
  must be the retreat pose, free of feed-forward. Ending on the lift's braking step left it ~2.5 cm
  below the tip, and the next move dipped the blade to ~1 cm over the block just pushed."""
  _, pos, ctrl_tip = push_batch
  z_ret = pos[:, 2] + _size("small block")[2] / 2 + P.PrimitiveConfig().retreat
  assert np.all(np.abs(ctrl_tip[:, 2] - z_ret) < 0.003), (ctrl_tip[:, 2], z_ret)


@pytest.mark.slow  # MJX-JAX compile: 3-10 min on the shared 2-core CPU (seconds once cached)
def test_pick_place_on_mjx_jax_one_env_vmapped():
  w = W.World(W.WorldConfig(num_slots=NUM_SLOTS))
  lay, act = _pick_inputs()
  state = w.batch_reset(lay)
  out, info = jax.jit(jax.vmap(lambda s, a: P.pick_place(w, s, a)))(state, act)
  pos, quat = jax.vmap(w.object_poses)(out)
  _check_picks(jax.device_get(info), np.asarray(pos), np.asarray(quat))


@pytest.mark.slow  # MJX-JAX compile: minutes on the shared 2-core CPU
def test_push_on_mjx_jax_batched():
  w = W.World(W.WorldConfig(num_slots=NUM_SLOTS))
  lay = _stack([_layout([("small block", xy, yaw)], ee=L.SPATULA) for xy, yaw, _, _ in PUSHES])
  act = _stack([_action(p0, 1.0, p1, 0.0) for _, _, p0, p1 in PUSHES])
  out, info = jax.jit(lambda s, a: P.batch_run(w, s, a, "push"))(w.batch_reset(lay), act)
  info, pos = jax.device_get(info), np.asarray(jax.vmap(w.object_poses)(out)[0])[:, 0]
  bad = [i for i in range(N) if not _push_ok(info, pos, i)]
  assert not bad, bad
  assert np.all(info.steps <= 200), info.steps
