"""Task 13's push start keeps room for the blade.

On this CPU (MJX-Warp, 1000 L4 episodes, seed 7, HEAD 80efec1) the oracle failed attempts 116,
209, 434, 571 and 621 after the same sequence: a block parked in the lane (target (0.37, +-Y_LANE)),
then a second one pushed along its own y to 5 cm beyond it, then the inner one pushed into the
rectangle, whose blade start (pose0 - PUSH_BACKOFF d) `push_start` put on the outer block (xy gap
-0.16 to +0.05 cm). (The blow-ups themselves were traced later to the push-start IK column's
branch change, fixed in `vimajax.motion._column`; the room kept here is the push's descent
tolerance.) The scene below is attempt 116's state before its step 7 (the Records: xy, yaw of
slots 2-7). Kinematic (no physics); the push's descent tolerance (`PrimitiveConfig.push_align_tol`,
1 cm) is the room the blade needs. Both tests fail with the oracle of 80efec1.
"""
import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.oracles import ORACLE_SEED
from vimajax import rollout as R
from vimajax.motion import PrimitiveConfig
from vimajax.sim_source import request_keys
from vimajax.tasks import base, kinematic, sweep_push, sweeps

TASK, LEVEL, ATTEMPT = "sweep_without_touching", "L4", 116
ROOM = PrimitiveConfig().push_align_tol
# attempt 116 before step 7: slot 2 in the rectangle, 3 parked in the lane, 4 beside the line
# (phase 2, about to go to the lane), 5-7 distractors
SCENE = {2: (0.3374, 0.1120, 1.6855), 3: (0.3920, 0.2109, 4.4087), 4: (0.4764, 0.2601, 5.9623),
         5: (0.6055, -0.1363, 4.5956), 6: (0.6297, -0.1867, 2.3758), 7: (0.7304, -0.1796, 5.1139)}


def _episode_and_state():
  ts = R.TaskSet([TASK], LEVEL, bonus_steps=0, construction_limit=False)
  keys = jnp.asarray(request_keys([(TASK, ATTEMPT, ORACLE_SEED)], LEVEL))
  ep = jax.tree.map(lambda x: x[0], R.make_sampler(ts)(keys, jnp.full(1, ts.task_id(TASK),
                                                                         jnp.int32)))
  assert int(ep.params[sweeps.P_N]) == 3 and int(ep.params[sweeps.P_REQUIRED]) == 3
  pos, quat = (np.array(x) for x in base.initial_object_pose(ep.layout))
  for s, (x, y, yaw) in SCENE.items():
    pos[s, :2] = (x, y)
    quat[s] = np.asarray(base.quat_of_yaw(yaw))
  return ep, jnp.asarray(pos), jnp.asarray(quat)


def _blade_start_gaps(ep, pos, quat, action):
  """xy gap [S] of the blade at the push's start to each object (inf for fixed or inactive)."""
  d = sweep_push.push_direction(action.pose0_position, action.pose1_position)
  blade = action.pose0_position - sweep_push.PUSH_BACKOFF * d
  gaps = jax.vmap(lambda xy, q: sweep_push.blade_footprint_gap(blade, d, xy, q))(pos[:, :2], quat)
  movable = ep.layout.active & ~ep.layout.fixed
  return np.where(np.asarray(movable), np.asarray(gaps), np.inf)


def _pushed_slot(ep, pos, action):
  """The swept block whose centre lies on the push line, 0-4.5 cm ahead of pose0."""
  p0, p1 = np.asarray(action.pose0_position), np.asarray(action.pose1_position)
  d = (p1 - p0) / np.linalg.norm(p1 - p0)
  rel = np.asarray(pos[:, :2]) - p0
  along, lat = rel @ d, np.abs(rel[:, 0] * d[1] - rel[:, 1] * d[0])
  ok = np.isin(np.arange(len(lat)), sweeps.SWEPT) & np.asarray(ep.layout.active)
  ok &= (along > -0.002) & (along < 0.047)
  assert ok.any(), (p0, p1)
  return int(np.argmin(np.where(ok, lat, np.inf)))


def test_touching_oracle_starts_every_push_with_room_for_the_blade():
  """The kinematic oracle from attempt 116's step-7 state to the end: every push succeeds and
  starts with the blade at least ROOM from every object but the one it pushes (the old oracle
  parked slot 4 5 cm behind slot 3 and started the next push 0.16 cm over it)."""
  from vimajax import tasks
  task = tasks.get_task(TASK)
  ep, pos, quat = _episode_and_state()
  state = task.init_state(ep)
  state, _, _ = task.evaluate(ep, state, pos, quat, True)
  assert np.asarray(state.remaining).tolist()[:3] == [False, True, True]
  oracle = jax.jit(lambda st, p, q: task.oracle(None, ep, st, p, q))
  check = lambda s, p, q: sweeps.constraint_check(ep, s, p, q)
  step = jax.jit(lambda st, p, q, a: kinematic.apply_push(ep, st, p, q, a, check))
  ev = jax.jit(lambda st, p, q: task.evaluate(ep, st, p, q, True))
  for k in range(8):
    a = oracle(state, pos, quat)
    pushed = _pushed_slot(ep, pos, a)
    gaps = _blade_start_gaps(ep, pos, quat, a)
    gaps[pushed] = np.inf
    assert gaps.min() >= ROOM - 1e-4, (k, np.asarray(a.pose0_position), np.asarray(a.pose1_position),
                                       gaps.round(4))
    pos, quat, state = step(state, pos, quat, a)
    state, succ, fail = ev(state, pos, quat)
    assert not bool(fail), k
    if bool(succ):
      return
  raise AssertionError("not done in 8 pushes")


def test_touching_push_start_keeps_the_blade_off_the_block_behind():
  """Slot 3 pushed into the rectangle with slot 4 6.5 cm straight behind it: the largest backoff
  that keeps slot 4 out of the blade's corridor (the old rule) leaves the blade < ROOM from it;
  pose0 now lies where the blade has ROOM from slot 4 and is still off slot 3."""
  from vimajax import tasks
  t13 = tasks.get_task(TASK).module
  ep, pos, quat = _episode_and_state()
  target = jnp.array([0.39, 0.0])
  d = np.asarray(sweep_push.push_direction(pos[3, :2], target))
  pos = pos.at[4, :2].set(pos[3, :2] - 0.065 * d)
  pose0 = t13.push_start(ep, pos, quat, 3, target)
  a = base.Action(pose0, jnp.array([0.0, 0.0, 0.0, 1.0]), target, jnp.array([0.0, 0.0, 0.0, 1.0]))
  gaps = _blade_start_gaps(ep, pos, quat, a)
  assert gaps[4] >= ROOM - 1e-4, gaps.round(4)
  assert gaps[3] > 0.0, gaps.round(4)  # the blade starts behind the block it pushes, not on it
  assert float(np.linalg.norm(np.asarray(pose0 - pos[3, :2]))) > 0.0  # still backed off
