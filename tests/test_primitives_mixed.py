"""`primitives.batch_run_mixed`: a batch of suction pick-place and spatula push envs in ONE loop
gives each env the trajectory and info it gets from the two separate `batch_run` loops (the
pick-place loop, then the push loop, as `PhysicsExecutor` ran them), and the loop runs
max(per-env steps) iterations instead of the sum of the two loops' maxima.

Envs: 0 a suction pick-place of a block, 1 a spatula push of a small block, 2 a suction env with
a NaN action (fails at once and stands still). The loop iterations are counted with a debug
callback on `batch_contacts`, which the batched loop calls once per iteration outside the vmap.
MJX-Warp (what the GPU runs; compiles in seconds here) by default; MJX-JAX compiles for minutes
on the shared CPU and is marked slow.
"""
import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimajax import layout as L
from vimajax import primitives as P
from vimajax import world as W
from vimajax.assets import encyclopedia as E

NUM_SLOTS = 2
N = 3
KINDS = [P.PICK, P.PUSH, P.PICK]


def _type(name):
  return next(i for i, o in enumerate(E.OBJECTS) if o.name == name)


def _layout(name, xy, yaw, ee):
  o = E.OBJECTS[_type(name)]
  size = tuple(o.size_high if o.size_follows_sample else o.extent)
  lay = L.Layout.empty(NUM_SLOTS)
  lay = lay.replace(obj_type=lay.obj_type.at[0].set(_type(name)),
                    size=lay.size.at[0].set(jnp.array(size)),
                    pos=lay.pos.at[0].set(jnp.array([xy[0], xy[1], size[2] / 2])),
                    yaw=lay.yaw.at[0].set(yaw), active=lay.active.at[0].set(True))
  return lay.replace(ee=jnp.asarray(ee, jnp.int32))


def _action(p0, yaw0, p1, yaw1):
  q = lambda y: np.array([0.0, 0.0, np.sin(y / 2), np.cos(y / 2)], np.float32)  # VIMA xyzw
  return dict(pose0_position=np.array(p0, np.float32), pose0_rotation=q(yaw0),
              pose1_position=np.array(p1, np.float32), pose1_rotation=q(yaw1))


def _stack(items):
  return jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *items)


def _inputs():
  nan = _action((0.55, 0.0), 0.0, (0.4, 0.2), 0.0)
  nan["pose0_position"] = np.array([np.nan, 0.0], np.float32)
  lay = _stack([_layout("block", (0.5, -0.2), 0.3, L.SUCTION),
                _layout("small block", (0.5, 0.0), 0.0, L.SPATULA),
                _layout("block", (0.55, 0.2), 0.0, L.SUCTION)])
  act = _stack([_action((0.5, -0.2), 0.3, (0.4, 0.25), 1.2),
                _action((0.45, 0.0), 1.0, (0.65, 0.0), 0.0), nan])
  return lay, act


@contextlib.contextmanager
def _counting_loop_iterations():
  """Counts the batched loop's iterations (one `batch_contacts` call each) while tracing and
  running inside the block. Yields a list whose length is the count."""
  calls, orig = [], P.batch_contacts

  def counted(world, states):
    jax.debug.callback(lambda: calls.append(1))
    return orig(world, states)

  P.batch_contacts = counted
  try:
    yield calls
  finally:
    P.batch_contacts = orig


def _masked(act, on):
  return {k: jnp.where(jnp.asarray(on)[:, None], v, jnp.nan) for k, v in act.items()}


def _run_both(world):
  lay, act = _inputs()
  state = world.batch_reset(lay)
  pick = np.array(KINDS) == P.PICK
  with _counting_loop_iterations() as n_sep:
    def separate(s, a):
      s1, info_pick = P.batch_run(world, s, _masked(a, pick), "pick_place")
      s2, info_push = P.batch_run(world, s1, _masked(a, ~pick), "push")
      return s2, jax.tree_util.tree_map(lambda x, y: jnp.where(pick, x, y), info_pick, info_push)
    sep, sep_info = jax.block_until_ready(jax.jit(separate)(state, act))
    n_sep = len(n_sep)
  with _counting_loop_iterations() as n_mix:
    mix, mix_info = jax.block_until_ready(
        jax.jit(lambda s, a: P.batch_run_mixed(world, s, a, jnp.asarray(KINDS)))(state, act))
    n_mix = len(n_mix)
  poses = jax.jit(jax.vmap(world.object_poses))
  return dict(state=state, sep=sep, mix=mix, sep_info=jax.device_get(sep_info),
              mix_info=jax.device_get(mix_info), n_sep=n_sep, n_mix=n_mix,
              sep_poses=jax.device_get(poses(sep)), mix_poses=jax.device_get(poses(mix)))


@pytest.fixture(scope="module")
def warp_world():
  return W.World(W.WorldConfig(impl="warp", num_slots=NUM_SLOTS, num_envs=N))


@pytest.fixture(scope="module")
def warp_runs(warp_world):
  return _run_both(warp_world)


def _check_same(r):
  si, mi = r["sep_info"], r["mix_info"]
  print(f"\nsteps per env {mi.steps.tolist()}; loop iterations: separate {r['n_sep']}, "
        f"mixed {r['n_mix']}")
  # The primitives did their work (not a vacuous comparison of two envs that stood still).
  assert bool(mi.grasped[0]) and not bool(mi.failed[0]) and not bool(mi.failed[1])
  assert bool(mi.failed[2]) and int(mi.steps[2]) == 0
  assert int(mi.steps[0]) > 0 and int(mi.steps[1]) > 0
  for f in ("settled", "failed", "grasped", "steps"):
    np.testing.assert_array_equal(getattr(mi, f), getattr(si, f), err_msg=f)
  sd, md = r["sep"].data, r["mix"].data
  print(f"max |qpos mixed - separate| {np.abs(np.asarray(md.qpos) - np.asarray(sd.qpos)).max():.3g}")
  np.testing.assert_allclose(np.asarray(md.qpos), np.asarray(sd.qpos), rtol=0, atol=1e-6)
  np.testing.assert_allclose(np.asarray(md.qvel), np.asarray(sd.qvel), rtol=0, atol=1e-5)
  np.testing.assert_array_equal(np.asarray(md.eq_active), np.asarray(sd.eq_active))
  np.testing.assert_array_equal(np.asarray(r["mix"].held), np.asarray(r["sep"].held))
  for a, b in zip(r["mix_poses"], r["sep_poses"]):
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
  # The pushed block moved along +x; the NaN env is untouched.
  assert r["mix_poses"][0][1, 0, 0] > 0.55
  np.testing.assert_array_equal(np.asarray(md.qpos[2]), np.asarray(r["state"].data.qpos[2]))


def _check_iterations(r):
  steps = r["mix_info"].steps
  pick_max = int(steps[np.array(KINDS) == P.PICK].max())
  push_max = int(steps[np.array(KINDS) == P.PUSH].max())
  assert r["n_sep"] == pick_max + push_max  # the two loops, one after the other
  assert r["n_mix"] == int(steps.max()) < r["n_sep"]


def test_mixed_loop_matches_separate_loops_on_warp(warp_runs):
  _check_same(warp_runs)


def test_mixed_loop_runs_the_longest_env_only_on_warp(warp_runs):
  _check_iterations(warp_runs)


@pytest.mark.slow  # MJX-JAX compile of three primitive loops: minutes on the shared 2-core CPU
def test_mixed_loop_matches_separate_loops_on_mjx_jax():
  r = _run_both(W.World(W.WorldConfig(num_slots=NUM_SLOTS)))
  _check_same(r)
  _check_iterations(r)


def test_physics_executor_runs_one_loop_with_the_same_result(warp_world, warp_runs):
  """`PhysicsExecutor.execute_info` with both end effectors in use: the kinds come from the
  layouts' end effectors, a non-live env gets a NaN action (stands still, `failed` masked), and
  the live envs end exactly as under the two separate loops."""
  from flax import struct
  from vimajax import rollout as R
  from vimajax.tasks.base import Action

  @struct.dataclass
  class Ep:  # the only Episode field the executor reads
    layout: L.Layout

  lay, act = _inputs()
  act = dict(act, pose0_position=act["pose0_position"].at[2].set(jnp.array([0.55, 0.2])))
  ex = R.PhysicsExecutor(warp_world)
  assert L.SUCTION in ex.ees and L.SPATULA in ex.ees
  live = jnp.array([True, True, False])
  with _counting_loop_iterations() as n:
    es, flags, failed = jax.jit(lambda es, a: ex.execute_info(
        es, Ep(lay), Action(**a), live, jnp.zeros(N), lambda e, s, p, q: s + 1))(
            warp_runs["state"], act)
    n = len(n)
  np.testing.assert_array_equal(np.asarray(es.data.qpos), np.asarray(warp_runs["sep"].data.qpos))
  np.testing.assert_array_equal(failed, [False, False, False])
  np.testing.assert_array_equal(flags, [1, 1, 0])  # the check ran; a non-live env keeps its state
  assert n == int(warp_runs["mix_info"].steps.max())


def test_bad_kinds_name_the_choices(warp_world):
  lay, act = _inputs()
  with pytest.raises(ValueError, match="pick_place, push"):
    P.kind_ids(["pick_place", "grasp"])
  with pytest.raises(ValueError, match="PICK=0 .*PUSH=1"):
    P.kind_ids(np.array([0, 2]))
  np.testing.assert_array_equal(P.kind_ids(["push", "pick_place"]), [P.PUSH, P.PICK])
  states = jax.eval_shape(warp_world.batch_reset, lay)
  with pytest.raises(ValueError, match=r"shape \(3,\)"):
    P.batch_run_mixed(warp_world, states, act, np.zeros(2, np.int32))


def test_traced_invalid_kind_starts_done_and_failed(warp_world, warp_runs):
  """A kind code outside PICK / PUSH that only shows up under jit: that env's controller starts
  done and failed (so it stands still and reports failed); the others start live with the
  initial controller of their kind (plan level: no physics compile)."""
  _, act = _inputs()
  act = dict(act, pose0_position=act["pose0_position"].at[2].set(jnp.array([0.55, 0.2])))
  cfg = P.with_model(P.PrimitiveConfig(), warp_world.m, warp_world.ix.arm_dof)
  start = jax.jit(jax.vmap(lambda s, a, k: P._start_mixed(warp_world, cfg, s, a, k)))
  plan, c0 = start(warp_runs["state"], act, jnp.array([P.PICK, P.PUSH, 7]))
  np.testing.assert_array_equal(plan.ok, [True, True, False])
  np.testing.assert_array_equal(c0.done, [False, False, True])
  np.testing.assert_array_equal(c0.failed, [False, False, True])
  np.testing.assert_array_equal(plan.is_push, [False, True, False])
  # The home tip (0.312 m) lies between the push cap (0.31) and the pick-place cap (0.32): the
  # push env starts at its cap, the pick env at the tip: each got its own kind's controller.
  cfg = P.PrimitiveConfig()
  assert float(c0.z[0]) > cfg.push_top_height and c0.z[1] == np.float32(cfg.push_top_height)


def test_mixed_loop_full_precision(warp_world):
  """Every dot of the mixed loop (both plans, both controllers, physics) at full precision, as
  `batch_run`'s (tests/test_precision.py): TF32 on the GPU breaks the IK self-check."""
  from test_precision import reduced_precision_dots
  lay, act = _inputs()
  states = jax.eval_shape(warp_world.batch_reset, lay)
  jaxpr = jax.make_jaxpr(lambda s, a: P.batch_run_mixed(warp_world, s, a, jnp.asarray(KINDS)))(
      states, act)
  assert reduced_precision_dots(jaxpr) == []
