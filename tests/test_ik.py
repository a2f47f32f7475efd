"""FK against MuJoCo, the jittable IK against mink, limits, tool-down, reachability, timing."""
import os
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from vimajax import ik
from vimajax import kinematics as kin

XML = os.path.join(os.path.dirname(os.path.dirname(__file__)), "mjcf", "ur5e.xml")
HOME = jnp.asarray(kin.HOME, jnp.float32)
POS_TOL, ROT_TOL = 1e-3, np.deg2rad(1.0)  # IK agreement with mink (issue 3)


@pytest.fixture(scope="module")
def model():
  return mujoco.MjModel.from_xml_path(XML)


@pytest.fixture(scope="module")
def batched_solve():
  return jax.jit(jax.vmap(lambda p, y, q0: ik.solve(p, y, q0)))


def _site_pose(m, q, name="tool_tip"):
  d = mujoco.MjData(m)
  d.qpos[:6] = q
  mujoco.mj_kinematics(m, d)
  return d.site(name).xpos.copy(), d.site(name).xmat.reshape(3, 3).copy()


def _workspace_targets(seed, n):
  """Uniform targets over the table (spec §1.2) and 0-0.35 m above it, any yaw."""
  rng = np.random.default_rng(seed)
  pos = np.stack([rng.uniform(0.25, 0.75, n), rng.uniform(-0.5, 0.5, n),
                  rng.uniform(0.0, 0.35, n)], axis=1).astype(np.float32)
  yaw = rng.uniform(-np.pi, np.pi, n).astype(np.float32)
  return pos, yaw


def test_fk_matches_mujoco_sites(model):
  fk = jax.jit(jax.vmap(kin.fk_tool_tip))
  fk6 = jax.jit(jax.vmap(kin.fk_flange))
  qs = np.random.default_rng(0).uniform(-2 * np.pi, 2 * np.pi, (50, 6))
  pos, rot = fk(jnp.asarray(qs, jnp.float32))
  pos6, rot6 = fk6(jnp.asarray(qs, jnp.float32))
  for i, q in enumerate(qs):
    p_ref, r_ref = _site_pose(model, q)
    assert np.abs(np.asarray(pos[i]) - p_ref).max() < 1e-5
    assert np.abs(np.asarray(rot[i]) - r_ref).max() < 1e-5
    p6_ref, _ = _site_pose(model, q, "tool0")
    assert np.abs(np.asarray(pos6[i]) - p6_ref).max() < 1e-5
    # tool0 is 0.12 m behind tool_tip along the tool axis (the tip frame's -z)
    assert np.allclose(p_ref - p6_ref, -kin.TIP_OFFSET * r_ref[:, 2], atol=1e-9)


def test_home_pose_points_down_in_front(model):
  p, r = _site_pose(model, kin.HOME)
  np.testing.assert_allclose(p, [0.4869, 0.10915, 0.31186], atol=1e-4)
  np.testing.assert_allclose(r, np.eye(3), atol=1e-9)  # identity = tool straight down, yaw 0


def test_ik_agrees_with_mink_on_random_reachable_targets(model, batched_solve):
  pos, yaw = _workspace_targets(1, 200)
  q, ok, err_pos, err_rot = map(np.asarray, batched_solve(pos, yaw, jnp.tile(HOME, (200, 1))))
  unreachable = int((~ok).sum())
  print(f"\nunreachable: {unreachable} of 200 uniform workspace targets")
  assert unreachable < 20  # only the far corners high above the table are out of reach
  idx = np.flatnonzero(ok)[:50]
  assert len(idx) == 50
  same_branch = 0
  for i in idx:
    q_mink, converged, _ = ik.mink_solve(model, pos[i], yaw[i], kin.HOME)
    assert converged, (pos[i], yaw[i])
    p_j, r_j = _site_pose(model, q[i])
    p_m, r_m = _site_pose(model, q_mink)
    r_target = np.asarray(kin.yaw_rotation(jnp.float32(yaw[i])))
    assert np.linalg.norm(p_j - pos[i]) < POS_TOL and np.linalg.norm(p_m - pos[i]) < POS_TOL
    assert np.linalg.norm(p_j - p_m) < POS_TOL
    assert float(kin.rotation_error(jnp.asarray(r_j), jnp.asarray(r_m))) < ROT_TOL
    assert float(kin.rotation_error(jnp.asarray(r_j), jnp.asarray(r_target))) < ROT_TOL
    dq = np.abs(np.asarray(kin.wrap_angle(jnp.asarray(q[i] - q_mink))))
    if dq.max() < 0.1:  # same branch: the joints agree, not only the pose
      same_branch += 1
      assert dq.max() < 2e-3
  print(f"same branch as mink: {same_branch} of 50")
  assert same_branch >= 45


def test_joint_limits_and_tool_down(batched_solve):
  pos, yaw = _workspace_targets(2, 256)
  q, ok, err_pos, err_rot = map(np.asarray, batched_solve(pos, yaw, jnp.tile(HOME, (256, 1))))
  assert np.all(q >= kin.JOINT_LOWER - 1e-6) and np.all(q <= kin.JOINT_UPPER + 1e-6)
  assert np.all(q[:, 2:] >= -np.pi - 1e-6) and np.all(q[:, 2:] < np.pi + 1e-6)  # VIMA's wrap
  assert np.all(err_pos[ok] < 1e-5) and np.all(err_rot[ok] < 1e-4)
  _, rot = jax.vmap(kin.fk_tool_tip)(jnp.asarray(q))
  tool_axis = -np.asarray(rot)[:, :, 2]
  angle = np.degrees(np.arccos(np.clip(tool_axis @ np.array([0.0, 0.0, -1.0]), -1, 1)))
  assert np.all(angle[ok] < 1.0)


def test_unreachable_targets_are_flagged(model):
  far = [(0.75, 0.5, 0.35, 0.0), (0.75, -0.5, 0.35, 1.0), (1.2, 0.0, 0.1, 0.0)]
  for x, y, z, yaw in far:
    q, ok, err_pos, _ = ik.solve(jnp.array([x, y, z]), jnp.float32(yaw), HOME)
    assert not bool(ok) and float(err_pos) > 1e-3
    assert np.all(np.asarray(q) >= kin.JOINT_LOWER) and np.all(np.asarray(q) <= kin.JOINT_UPPER)
    _, converged, _ = ik.mink_solve(model, (x, y, z), yaw, kin.HOME)
    assert not converged  # the reachability definition agrees with mink


def test_branch_follows_q_init_and_unwrapped_mode():
  target, yaw = jnp.array([0.5, -0.2, 0.05]), jnp.float32(3.0)
  q_wrap, ok, _, _ = ik.solve(target, yaw, HOME)
  assert bool(ok)
  # near yaw +-pi the wrapped wrist_3 is near -pi; without wrapping, a q_init near +pi keeps it
  q_init = HOME.at[5].set(np.pi)
  q_near, ok2, err_pos, err_rot = ik.solve(target, yaw, q_init, wrap=False)
  assert bool(ok2) and float(err_pos) < 1e-5 and float(err_rot) < 1e-4
  assert abs(float(q_near[5]) - np.pi) < abs(float(q_wrap[5]) - np.pi)
  # refinement keeps an exact solution exact
  q_ref, ok3, err_pos3, _ = ik.solve(target, yaw, HOME, refine_iters=2)
  assert bool(ok3) and float(err_pos3) < 1e-5
  np.testing.assert_allclose(np.asarray(q_ref), np.asarray(q_wrap), atol=1e-4)


def test_ik_is_deterministic_and_times_batch_64(batched_solve):
  pos, yaw = _workspace_targets(3, 64)
  q0 = jnp.tile(HOME, (64, 1))
  first = batched_solve(pos, yaw, q0)
  jax.block_until_ready(first)
  t = time.perf_counter()
  reps = 20
  for _ in range(reps):
    out = batched_solve(pos, yaw, q0)
    jax.block_until_ready(out)
  per_solve = (time.perf_counter() - t) / reps / 64
  print(f"\njittable IK: {per_solve * 1e6:.1f} us per solve (CPU, batch 64, after compile)")
  np.testing.assert_array_equal(np.asarray(out[0]), np.asarray(first[0]))
  assert per_solve < 1e-3
