"""World, on both MJX impls (jax, and warp: its kernels run on the CPU too): MJX vs MuJoCo C, no
recompilation, fixed objects, suction hook, queries.

One 4-slot world per impl and one batch size (2) so that reset and a 10-step program compile once
per session (the persistent cache in tests/conftest.py makes reruns fast).
"""
import numpy as np
import jax
import jax.numpy as jnp
import mujoco
import pytest

from vimajax import layout as L
from vimajax.assets import encyclopedia as E
from vimajax.world import World, WorldConfig, WorldError

SLOTS = 4
NSTEP = 10  # physics steps per compiled call
POS_TOL = 2e-3  # m, MJX (float32) vs MuJoCo C (float64) object positions after 100 steps
QUAT_TOL = 1e-3  # 1 - |<q_mjx, q_c>|
ARM_TOL = 1e-4  # rad


def _layout(entries, ee=L.SUCTION):
  """entries: (type name, (x, y), dz above resting, yaw); the rest of the slots are empty."""
  lay = jax.device_get(L.Layout.empty(SLOTS))
  f = {k: np.array(getattr(lay, k)) for k in ("obj_type", "size", "texture", "pos", "yaw",
                                              "fixed", "active")}
  for i, (name, xy, dz, yaw) in enumerate(entries):
    o = E.get_object(name)
    ext = np.array(E.geometry_size(name, o.size_high))
    f["obj_type"][i], f["size"][i], f["texture"][i] = E.object_index(name), ext, i
    f["pos"][i], f["yaw"][i] = (xy[0], xy[1], ext[2] / 2 + dz), yaw
    f["fixed"][i], f["active"][i] = not o.movable, True
  return L.Layout(**{k: jnp.asarray(v) for k, v in f.items()}, ee=jnp.asarray(ee, jnp.int32))


def _stack(*lays):
  return jax.tree.map(lambda *x: jnp.stack(x), *lays)


@pytest.fixture(scope="module", params=["jax", "warp"])
def world(request):
  return World(WorldConfig(num_slots=SLOTS, impl=request.param, num_envs=2))


@pytest.fixture(scope="module")
def fns(world):
  return dict(tip=jax.jit(jax.vmap(world.tip_touches)), contacts=jax.jit(jax.vmap(world.contacts)),
              speed=jax.jit(jax.vmap(world.max_object_speed)),
              attach=jax.jit(jax.vmap(world.attach)), release=jax.jit(jax.vmap(world.release)),
              poses=jax.jit(jax.vmap(world.object_poses)), tip_pose=jax.jit(jax.vmap(world.tool_tip_pose)))


HETERO = (
    # Objects well apart: the comparison is of falling and resting, not of chaotic collisions.
    _layout([("block", (0.35, 0.1), 0.02, 0.3), ("letter A", (0.6, 0.2), 0.0, 1.0),
             ("bowl", (0.5, -0.3), 0.0, 0.0)]),
    _layout([("container", (0.45, 0.25), 0.0, 0.2), ("star", (0.6, -0.1), 0.015, 0.5),
             ("L-shaped block", (0.35, -0.25), 0.005, 2.0), ("pan", (0.62, -0.35), 0.0, 0.0)],
            ee=L.SPATULA),
)


def _run(world, state, ctrl, n):
  for _ in range(n // NSTEP):
    state = world.batch_step(state, ctrl, NSTEP)
  return state


def test_mjx_matches_mujoco_c_heterogeneous(world):
  lays = _stack(*HETERO)
  s = world.batch_reset(lays)
  ctrl = s.data.ctrl + jnp.array([0.2, -0.1, 0.1, 0.0, 0.1, 0.3])
  s = _run(world, s, ctrl, 100)
  ix = world.ix
  for e, lay in enumerate(HETERO):
    m = world.host_model(lay)
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MIDPHASE  # static BVH ignores parked geoms
    d = mujoco.MjData(m)
    d.qpos[:] = np.asarray(world.reset_qpos(lay))
    d.ctrl[:] = np.asarray(ctrl[e])
    hold = np.asarray(world.slot_hold_pose(lay))
    still = ~np.asarray(lay.active) | np.asarray(lay.fixed)
    for _ in range(100):
      mujoco.mj_step(m, d)
      d.qpos[ix.slot_qpos[still]] = hold[still]
      d.qvel[ix.slot_dof[still]] = 0.0
    qx, qc = np.asarray(s.data.qpos[e]), d.qpos
    np.testing.assert_allclose(qx[ix.slot_qpos][:, :3], qc[ix.slot_qpos][:, :3], atol=POS_TOL)
    dots = np.abs((qx[ix.slot_qpos][:, 3:] * qc[ix.slot_qpos][:, 3:]).sum(-1))
    assert (1 - dots < QUAT_TOL).all()
    np.testing.assert_allclose(qx[ix.arm_qpos], qc[ix.arm_qpos], atol=ARM_TOL)
    # The dropped objects did fall (the comparison is not of a frozen scene).
    moved = np.abs(qc[ix.slot_qpos][:, 2] - hold[:, 2])
    assert moved[np.asarray(lay.active) & ~np.asarray(lay.fixed)].max() > 4e-3


def test_fixed_and_empty_slots_hold_their_pose(world, fns):
  lays = _stack(*HETERO)
  s0 = world.batch_reset(lays)
  s = _run(world, s0, s0.data.ctrl, 30)
  ix = world.ix
  still = np.asarray(~lays.active | lays.fixed)
  q0, q = np.asarray(s0.data.qpos), np.asarray(s.data.qpos)
  for e in range(2):
    np.testing.assert_array_equal(q[e][ix.slot_qpos[still[e]]], q0[e][ix.slot_qpos[still[e]]])
  pos, quat = fns["poses"](s)
  assert pos.shape == (2, SLOTS, 3) and quat.shape == (2, SLOTS, 4)
  # A resting movable object touches the ground, not the tool; speeds settle.
  c = np.asarray(fns["contacts"](s))
  assert c[0, 0, 2 + 1] and not c[0, 1, 2 + 1]  # env 0: letter A on the ground
  # settle (spec 1.6): steps until movable objects are slower than 5 mm/s.
  falling = world.batch_step(s0, s0.data.ctrl, NSTEP)
  assert np.asarray(fns["speed"](falling)).min() > 0.1  # dropped objects in both envs
  settled, n = world.batch_settle(falling, 400)
  assert (np.asarray(n) < 400).all() and (np.asarray(fns["speed"](settled)) < 5e-3).all()


def _assert_rows_from(world, out, sources):
  """Row e of every batched leaf of `out` (MJX-Warp's Data internals included, its shared leaves
  left out) equals row j of state src, for sources[e] = (src, j)."""
  from vimajax import shared_contacts
  per_env = shared_contacts.per_env_leaf(world.config.impl)
  trees = [jax.tree_util.tree_leaves_with_path(t) for t in [out] + [src for src, _ in sources]]
  checked = 0
  for (path, x), *rest in zip(*trees):
    if not per_env(path):
      continue
    for e, ((_, leaf), (_, j)) in enumerate(zip(rest, sources)):
      np.testing.assert_array_equal(x[e], leaf[j], err_msg=jax.tree_util.keystr(path))
    checked += 1
  assert checked > 20


def test_select_batch_takes_each_worlds_rows_and_contacts(world, fns):
  """Per env: new's state (every batched leaf, MJX-Warp's Data internals included) where taken,
  else old's; each world then reports the contacts of its own source (MJX-Warp: one shared
  buffer, merged by world)."""
  old = world.batch_reset(_stack(*HETERO))
  old = _run(world, old, old.data.ctrl, 2 * NSTEP)  # resting on the table: contacts
  new = world.batch_reset(_stack(HETERO[1], HETERO[0]))
  out = jax.jit(world.select_batch)(jnp.array([False, True]), new, old)
  _assert_rows_from(world, out, [(old, 0), (new, 1)])
  c_old, c_new, c_out = (np.asarray(fns["contacts"](s)) for s in (old, new, out))
  assert not np.array_equal(c_old[1], c_new[1])  # the sources differ where it matters
  np.testing.assert_array_equal(c_out[0], c_old[0])
  np.testing.assert_array_equal(c_out[1], c_new[1])


def test_put_batch_sets_the_slots_rows_and_their_lanes_contacts(world, fns):
  """Rows of a batch from states computed as a batch of other size (a refill's lanes, reset by
  one vmapped call): each slot's leaves and contacts come from its lane; a dropped lane (slot >= B)
  changes nothing. MJX-Warp tags the lanes' contacts 0..R-1, which must be re-tagged."""
  old = world.batch_reset(_stack(*HETERO))
  old = _run(world, old, old.data.ctrl, 2 * NSTEP)  # resting on the table: contacts
  slots = jnp.array([1, 2], jnp.int32)  # lane 0 -> env 1; lane 1 dropped (2 >= B)
  # 4 mm into the table, so that the reset reports contacts: lane 0 a lone block, lane 1 HETERO[1]
  lanes = _stack(_layout([("block", (0.45, 0.0), -0.004, 0.0)]), HETERO[1])
  lanes = lanes.replace(pos=lanes.pos.at[1, :, 2].add(-0.004))
  reset = jax.jit(jax.vmap(lambda l, i: world.reset(l, world_id=i)))
  new = reset(lanes, slots)
  out = jax.jit(world.put_batch)(old, slots, new)
  _assert_rows_from(world, out, [(old, 0), (new, 0)])  # env 1 from lane 0
  # each lane's own contacts: the same reset read with world ids 0..R-1 (its batch positions)
  c_lanes = np.asarray(fns["contacts"](reset(lanes, jnp.arange(2, dtype=jnp.int32))))
  c_old, c_out = np.asarray(fns["contacts"](old)), np.asarray(fns["contacts"](out))
  assert not np.array_equal(c_old[1], c_lanes[0])
  if world.config.impl == "warp":  # (MJX-JAX's reset reports no contacts)
    assert c_lanes[0].any() and not np.array_equal(c_lanes[1], c_lanes[0])
  np.testing.assert_array_equal(c_out[0], c_old[0])
  np.testing.assert_array_equal(c_out[1], c_lanes[0])


def test_no_recompilation_across_layouts(world):
  from vimajax.sample_render import random_layout
  before_r, before_s = world.batch_reset._cache_size(), world.batch_step._cache_size()
  for seed in range(3):
    lays = _stack(random_layout(seed, num_objects=3, num_slots=SLOTS),
                  random_layout(seed + 10, num_objects=SLOTS, num_slots=SLOTS, ee=L.SPATULA))
    s = world.batch_reset(lays)
    s = world.batch_step(s, s.data.ctrl, NSTEP)
    jax.block_until_ready(s)
    assert not np.isnan(np.asarray(s.data.qpos)).any()
  assert world.batch_reset._cache_size() == max(before_r, 1)
  assert world.batch_step._cache_size() == max(before_s, 1)


def test_suction_attach_carries_and_release_drops(world, fns):
  ix = world.ix
  s0 = world.batch_reset(_stack(*HETERO))
  tip, _ = fns["tip_pose"](s0)
  tip = np.asarray(tip[0])
  # env 0: a small block under the suction tip, 1 mm into the 5 mm tip sphere.
  h = E.get_object("small block").extent[2]
  lay0 = _layout([("small block", (tip[0], tip[1]), 0.0, 0.0), ("block", (0.6, -0.2), 0.0, 0.0),
                  ("container", (0.35, -0.3), 0.01, 0.0)])
  lay0 = lay0.replace(pos=lay0.pos.at[0, 2].set(tip[2] - 0.004 - h / 2))
  lays = _stack(lay0, HETERO[1])
  s = world.batch_reset(lays)
  s = fns["attach"](s, jnp.array([0, 1]))
  assert np.asarray(s.held).tolist() == [0, -1]  # env 1 uses the spatula: nothing attached
  home = s.data.ctrl
  s = _run(world, s, home, 40)
  assert bool(fns["tip"](s)[0, 0])
  assert abs(float(s.data.qpos[0, ix.slot_qpos[0, 2]]) - float(lay0.pos[0, 2])) < 2e-3
  # Move the arm: the block keeps its pose in the tool frame.
  def rel(st):
    p, _ = fns["poses"](st)
    t, r = fns["tip_pose"](st)
    return np.asarray(r[0]).T @ (np.asarray(p[0, 0]) - np.asarray(t[0]))
  r0 = rel(s)
  s = _run(world, s, home + jnp.array([0.15, 0.1, -0.1, 0.0, 0.0, 0.5]), 100)
  assert np.linalg.norm(np.asarray(fns["tip_pose"](s)[0][0]) - tip) > 0.03
  np.testing.assert_allclose(rel(s), r0, atol=3e-3)
  s = fns["release"](s)
  assert np.asarray(s.held).tolist() == [-1, -1]
  z_held = float(s.data.qpos[0, ix.slot_qpos[0, 2]])
  s = _run(world, s, s.data.ctrl, 20)
  assert float(s.data.qpos[0, ix.slot_qpos[0, 2]]) < z_held - 0.005  # falling
  assert float(fns["speed"](s)[0]) > 0.1


def test_attach_refuses_fixed_and_empty_slots(world, fns):
  s = world.batch_reset(_stack(*HETERO))
  s2 = fns["attach"](s, jnp.array([2, 3]))  # env 0: bowl (fixed); env 1: slot 3 = pan (fixed)
  assert np.asarray(s2.held).tolist() == [-1, -1]
  assert not np.asarray(s2.data.eq_active).any()


def test_bad_impl_raises():
  with pytest.raises(WorldError, match="valid: jax, warp"):
    World(WorldConfig(impl="cuda"))
  with pytest.raises(WorldError, match="valid: auto, warp, jax, none"):
    World(WorldConfig(impl="warp", graph_mode="cuda"))


def test_cuda_graph_modes_need_a_gpu(monkeypatch):
  from vimajax.world import _graph_mode
  for mode in ("warp", "warp_staged", "warp_staged_ex"):
    with pytest.raises(WorldError, match="valid on the CPU: auto, jax, none"):
      _graph_mode(mode, "cpu")
  monkeypatch.setenv("VIMAJAX_GRAPH_MODE", "warp_staged_ex")  # through auto too
  with pytest.raises(WorldError, match="need a GPU"):
    _graph_mode("auto", "cpu")
  assert _graph_mode("warp_staged_ex", "gpu") is not None


def test_graph_modes_map_to_warp():
  import warp as wp
  from vimajax.world import GRAPH_MODES, _graph_mode
  assert _graph_mode("auto") is None
  assert [_graph_mode(g) for g in GRAPH_MODES[1:]] == [
      wp.JaxCallableGraphMode.WARP, wp.JaxCallableGraphMode.JAX, wp.JaxCallableGraphMode.NONE,
      wp.JaxCallableGraphMode.WARP_STAGED, wp.JaxCallableGraphMode.WARP_STAGED_EX]


def test_graph_mode_from_environment(monkeypatch):
  import warp as wp
  from vimajax.world import _graph_mode
  monkeypatch.setenv("VIMAJAX_GRAPH_MODE", "none")
  assert _graph_mode("auto") == wp.JaxCallableGraphMode.NONE
  assert _graph_mode("jax") == wp.JaxCallableGraphMode.JAX  # an explicit mode wins
  monkeypatch.setenv("VIMAJAX_GRAPH_MODE", "fast")
  with pytest.raises(WorldError, match="valid: auto, warp, jax, none"):
    _graph_mode("auto")


def test_warp_batch_larger_than_num_envs_raises():
  w = World(WorldConfig(num_slots=SLOTS, impl="warp", num_envs=2))
  with pytest.raises(WorldError, match="num_envs >= 3"):
    w.batch_reset(_stack(*HETERO, HETERO[0]))
