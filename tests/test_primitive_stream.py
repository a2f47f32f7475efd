"""Continuous batching (`vimajax.primitive_stream.stream_run`) against lockstep batches
(`primitives.batch_run`): T = 6 pick-place trials through N = 3 MJX-Warp slots (CPU) give the same
outcomes, every trial is written once (a NaN action fails alone), bad input names the choices.

One compiled stream serves the default tests (a stream compiles in ~25 s here): rare refills
(every 50 steps, or once no slot is busy) through LANES = 2 < N lanes, so a refill with more ended
slots than lanes leaves one waiting, one with fewer drops its unused lane (see TRIALS), and the
lanes reset fewer envs than MJX-Warp's worlds (the GPU case: 656 lanes of 4096 slots). The default
schedule (refill every 8 steps, lanes = N) is the slow test.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimajax import layout as L
from vimajax import primitives as P
from vimajax import world as W
from vimajax.assets import encyclopedia as E
from vimajax.primitive_stream import stream_run

NUM_SLOTS, N = 3, 3
NAN_TRIAL = 5  # taken by a refill, mid-stream
LANES, REFILL_EVERY = 2, 51  # the default tests' stream: rare refills through fewer lanes than N

# (object, spawn xy, spawn yaw, place xy, tool yaw at pick, tool yaw at place): different types
# and turns, so the slots end at different steps and trials move between them.
# Steps (measured): 150, 143, 144, then ~163, 0. The first three slots all end in steps 103-152:
# the refill then has 3 ended slots for 2 lanes (one waits, `LANES`), and the next (step 153) has
# 1 ended slot for 2 lanes (the unused lane is dropped). test_stream_matches_lockstep_batches
# checks these conditions on the steps.
TRIALS = [
    ("block", (0.5, -0.2), 0.3, (0.4, 0.25), 0.3, 1.2),
    ("letter A", (0.62, 0.15), 0.0, (0.35, -0.3), 0.0, -2.8),
    ("heart", (0.55, 0.05), 0.7, (0.45, -0.15), 0.0, 1.5),
    ("small block", (0.45, 0.3), 0.0, (0.7, -0.35), 1.0, -1.0),
    ("shorter block", (0.35, 0.0), -0.5, (0.65, -0.1), 0.0, 2.5),
    ("block", (0.55, 0.0), 0.0, (0.4, 0.2), 0.0, 0.0),  # NaN action (NAN_TRIAL)
]
T = len(TRIALS)


def _type(name):
  return next(i for i, o in enumerate(E.OBJECTS) if o.name == name)


def _layout(name, xy, yaw):
  o = E.OBJECTS[_type(name)]
  size = jnp.asarray(o.size_high if o.size_follows_sample else o.extent, jnp.float32)
  lay = L.Layout.empty(NUM_SLOTS)
  return lay.replace(obj_type=lay.obj_type.at[0].set(_type(name)), size=lay.size.at[0].set(size),
                     pos=lay.pos.at[0].set(jnp.array([xy[0], xy[1], size[2] / 2])),
                     yaw=lay.yaw.at[0].set(yaw), active=lay.active.at[0].set(True),
                     ee=jnp.asarray(L.SUCTION, jnp.int32))


def _quat(yaw):  # VIMA (x, y, z, w)
  return np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)], np.float32)


def _inputs():
  lays, acts = [], []
  for i, (name, xy, yaw, p1, y0, y1) in enumerate(TRIALS):
    lays.append(_layout(name, xy, yaw))
    p1 = np.array([np.nan, p1[1]], np.float32) if i == NAN_TRIAL else np.array(p1, np.float32)
    acts.append(dict(pose0_position=np.array(xy, np.float32), pose0_rotation=_quat(y0),
                     pose1_position=p1, pose1_rotation=_quat(y1)))
  stack = lambda items: jax.tree.map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *items)
  return stack(lays), stack(acts)


@pytest.fixture(scope="module")
def world():
  return W.World(W.WorldConfig(impl="warp", num_slots=NUM_SLOTS, num_envs=N))


@pytest.fixture(scope="module")
def lockstep(world):
  """The trials in lockstep batches of N (batch_run). -> (pos [T, S, 3], quat, info [T])."""
  lay, act = _inputs()
  run = jax.jit(lambda s, a: P.batch_run(world, s, a, "pick_place"))
  poses = jax.jit(jax.vmap(world.object_poses))
  outs = []
  for b in range(0, T, N):
    part = lambda x, b=b: x[b:b + N]
    out, info = run(world.batch_reset(jax.tree.map(part, lay)), jax.tree.map(part, act))
    outs.append((*poses(out), info))
  return jax.device_get(jax.tree.map(lambda *x: jnp.concatenate(x), *outs))


def _stream(world, **schedule):
  lay, act = _inputs()
  (pos, quat), info = jax.jit(lambda l, a: stream_run(world, l, a, "pick_place", **schedule))(
      lay, act)
  return jax.device_get((pos, quat, info))


@pytest.fixture(scope="module")
def stream(world):
  return _stream(world, refill_every=REFILL_EVERY, lanes=LANES)


def _yaw(q):
  w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
  return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _assert_same(got, want):
  pos, quat, info = got
  pos0, quat0, info0 = want
  for i in range(T):
    print(f"trial {i}: steps {int(info.steps[i])} / {int(info0.steps[i])}, "
          f"{1000 * np.abs(pos[i, 0] - pos0[i, 0]).max():.3f} mm")
  np.testing.assert_allclose(pos[:, 0], pos0[:, 0], atol=1e-3)
  dyaw = np.angle(np.exp(1j * (_yaw(quat[:, 0]) - _yaw(quat0[:, 0]))))
  assert np.all(np.abs(dyaw) < np.deg2rad(1.0)), np.degrees(dyaw)
  np.testing.assert_array_equal(info.failed, info0.failed)
  np.testing.assert_array_equal(info.grasped, info0.grasped)
  np.testing.assert_array_equal(info.settled, info0.settled)
  assert np.all(np.abs(info.steps - info0.steps) <= 1), (info.steps, info0.steps)


@pytest.mark.slow  # the stream fixture (~53 s of the fresh-clone CI, session 19); lockstep is the default
def test_stream_matches_lockstep_batches(stream, lockstep):
  """Rare refills through LANES < N lanes: trials still match the lockstep batches."""
  _assert_same(stream, lockstep)
  info = stream[2]
  ok = np.arange(T) != NAN_TRIAL
  assert np.all(info.grasped[ok]) and not np.any(info.failed[ok])  # real pick-places
  # They end at different steps: a slot takes its next trial while the others are still busy.
  assert len(set(info.steps[ok].tolist())) > 1
  # The schedule of TRIALS' comment: the first N trials all end in the third refill period, so
  # its refill sees N > LANES ended slots; the LANES trials it starts outlast a period, so the
  # next refill sees 1 ended slot (the one that waited) for LANES lanes.
  first = info.steps[:N]
  assert 2 * REFILL_EVERY < first.min() and first.max() < 3 * REFILL_EVERY, first
  assert info.steps[N:N + LANES].min() > REFILL_EVERY


@pytest.mark.slow  # the stream fixture (~53 s of the fresh-clone CI, session 19); lockstep is the default
def test_every_trial_written_once_and_nan_action_fails_alone(stream):
  pos, _, info = stream
  assert np.all(info.steps >= 0)  # -1: a trial never written
  assert bool(info.failed[NAN_TRIAL]) and int(info.steps[NAN_TRIAL]) == 0
  np.testing.assert_allclose(pos[NAN_TRIAL, 0, :2], TRIALS[NAN_TRIAL][1], atol=1e-4)  # untouched
  # Each trial's object ends at its own place target: no outcome written to another trial's row.
  for i, (_, _, _, p1, _, _) in enumerate(TRIALS):
    if i != NAN_TRIAL:
      assert np.linalg.norm(pos[i, 0, :2] - np.array(p1)) < 0.01, i


def test_bad_input_names_the_choices(world):
  lay, act = _inputs()
  with pytest.raises(ValueError, match="pick_place, push"):
    stream_run(world, lay, act, "grasp")
  few = lambda x: x[:1]
  with pytest.raises(ValueError, match="T >= N"):
    stream_run(world, jax.tree.map(few, lay), jax.tree.map(few, act))
  with pytest.raises(ValueError, match=f"num_envs = {N}"):
    stream_run(world, lay, act, num_envs=N + 1)
  with pytest.raises(ValueError, match="leading axes must match"):
    stream_run(world, lay, jax.tree.map(few, act))
  with pytest.raises(ValueError, match="lanes"):
    stream_run(world, lay, act, lanes=0)


def test_default_lanes():
  """~3x the slots that end per refill period, at least 4, at most N."""
  from vimajax.primitive_stream import default_lanes
  assert default_lanes(N, 8) == N and default_lanes(16, 8) == 4 and default_lanes(4096, 8) == 656
  assert LANES < N and LANES < default_lanes(N, REFILL_EVERY)  # the default tests' stream


@pytest.mark.slow  # a second compiled stream (~25 s); the default tests run the same refill code
def test_outcomes_do_not_depend_on_the_refill_schedule(world, lockstep):
  """The default schedule (refill every 8 steps, lanes = default_lanes = N: every ended slot is
  refilled at once) gives the same trials as the lockstep batches, as the rare-refill stream does."""
  _assert_same(_stream(world), lockstep)


@pytest.mark.slow  # a third compiled stream (~25 s)
def test_rounds_schedule_gives_the_same_trials(world, lockstep):
  """rounds=True (refill_every ticks, then a refill, no cond) with LANES < N lanes: the same
  trials as the lockstep batches."""
  _assert_same(_stream(world, refill_every=REFILL_EVERY, lanes=LANES, rounds=True), lockstep)
