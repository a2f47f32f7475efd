"""The queued (episode-level continuous batching) rollout equals the lockstep rollout per episode.

Kinematic executor: a mixed batch of 1-step, multi-step and stuck (step-limit) episodes through
fewer slots than requests; every Records field equals `rollout.batched_rollout` (actions on the
executed steps), for any claim order, and padding rows beyond `count` stay empty.
The physics executor on MJX-Warp through the queue is checked against lockstep batches in
tests/test_sim_source_warp.py (the simulator source queues by default)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimajax import policy as P
from vimajax import rollout as R
from vimajax import rollout_queue as Q
from vimajax.tasks import TaskError, episode_key
from stuck_policy import stuck_on_visual_manipulation  # tests/stuck_policy.py

TASKS = ("visual_manipulation", "rearrange_then_restore", "sweep_without_exceeding")


def _episodes(ts, names, offset=0):
  tids = jnp.asarray([ts.task_id(n) for n in names], jnp.int32)
  keys = jnp.stack([episode_key(n, "train", offset + i) for i, n in enumerate(names)])
  eps = R.make_sampler(ts)(keys, tids)
  assert np.asarray(eps.ok).all()
  return eps, jax.vmap(lambda k: jax.random.fold_in(k, 7))(keys)


def assert_same_records(q, ref, rows=None):
  rows = np.arange(ref.steps.shape[0]) if rows is None else np.asarray(rows)
  h = lambda x: np.asarray(x)[rows]
  acted = np.asarray(ref.acted)
  for f in ("acted", "success", "failure", "obj_pos", "obj_quat", "final_success",
            "final_failure", "steps", "truncated", "limit"):
    np.testing.assert_array_equal(h(getattr(q, f)), np.asarray(getattr(ref, f)), err_msg=f)
  for f in ("pose0_position", "pose0_rotation", "pose1_position", "pose1_rotation"):
    np.testing.assert_array_equal(h(getattr(q.action, f))[acted],
                                  np.asarray(getattr(ref.action, f))[acted], err_msg=f)


@pytest.fixture(scope="module")
def kinematic():
  ts = R.TaskSet(TASKS, "train", bonus_steps=0, construction_limit=False)
  pol = stuck_on_visual_manipulation(ts)
  names = [TASKS[i % 3] for i in range(9)]
  eps, keys = _episodes(ts, names, offset=1)
  ref = R.make_rollout(ts, pol, R.KinematicExecutor(), include_oracle_goals=True)(eps, None, keys)
  run = Q.make_queued_rollout(ts, pol, R.KinematicExecutor(), num_envs=3,
                              include_oracle_goals=True)
  return ts, eps, keys, ref, run


def test_kinematic_queue_equals_lockstep(kinematic):
  ts, eps, keys, ref, run = kinematic
  steps = np.asarray(ref.steps)
  assert steps.max() > 2 and (steps == 1).any()  # mixed lengths, so slots refill unevenly
  assert np.asarray(ref.truncated).any() and np.asarray(ref.final_success).any()
  order = np.asarray(Q.claim_order(ts, eps.task_id, 9))  # the default: longest limit first
  assert np.asarray(ref.limit)[order].tolist() == sorted(np.asarray(ref.limit).tolist(), reverse=True)
  assert sorted(order.tolist()) == list(range(9))
  # Explicit orders only, so this module compiles one program for `run` (order=None, the default
  # computed in the loop, is run by test_start_lanes_give_the_same_records and
  # test_lockstep_runner_stops_early_and_skips_padding here, and with padding rows and refills
  # by tests/test_eval.py::test_oracle_protocol_needs_oracle_goals_on_rearrange).
  for o in (order, np.arange(9)[::-1].astype(np.int32)):
    assert_same_records(run(eps, None, keys, 9, o), ref)


def test_padding_rows_stay_empty(kinematic):
  ts, eps, keys, ref, run = kinematic
  order = np.asarray([4, 0, 7, 2, 5, 1, 3, 6, 8], np.int32)
  q = run(eps, None, keys, 5, order)
  # the default order runs the first `count` rows and leaves the rest
  default = np.asarray(Q.claim_order(ts, eps.task_id, 4))
  assert sorted(default[:4].tolist()) == [0, 1, 2, 3]
  assert_same_records(run(eps, None, keys, 4, default),
                      jax.tree.map(lambda x: np.asarray(x)[:4], ref), rows=np.arange(4))
  ran = order[:5]
  assert_same_records(q, jax.tree.map(lambda x: np.asarray(x)[ran], ref), rows=ran)
  idle = order[5:]
  assert not np.asarray(q.acted)[idle].any() and (np.asarray(q.steps)[idle] == 0).all()


def test_bad_slot_count(kinematic):
  ts, eps, keys, _, _ = kinematic
  with pytest.raises(TaskError, match="num_envs"):
    Q.queued_rollout(ts, P.oracle_policy(ts), R.KinematicExecutor(), eps, None, keys, 9,
                     num_envs=10)
  with pytest.raises(TaskError, match="queue"):
    Q.make_runner(ts, P.oracle_policy(ts), R.KinematicExecutor(), num_envs=3, queue=0)


def test_start_lanes_give_the_same_records(kinematic):
  """At most one slot claims per tick (the others wait) and only its carry is computed; the
  oracle's carry is its episode, so a carry scattered to the wrong slot would change the actions."""
  lanes = 1
  ts, eps, keys, ref, _ = kinematic
  pol = stuck_on_visual_manipulation(ts)

  def init_carry(episode, prompt):
    return pol.init_carry(episode, prompt)

  counted = P.Policy(pol.name, init_carry, pol.act)
  batched = []
  vm = jax.vmap

  def spy_vmap(f, *a, **k):
    g = vm(f, *a, **k)
    if f is init_carry:
      return lambda ep, pr: (batched.append(ep.task_id.shape[0]), g(ep, pr))[1]
    return g

  with pytest.MonkeyPatch.context() as mp:
    mp.setattr(Q.jax, "vmap", spy_vmap)
    run = Q.make_queued_rollout(ts, counted, R.KinematicExecutor(), num_envs=3,
                                include_oracle_goals=True, start_lanes=lanes)
    q = run(eps, None, keys, 9)
  assert batched == [lanes]  # the in-loop carries: `lanes` of them, not one per slot
  assert_same_records(q, ref)


def test_bad_start_lanes(kinematic):
  ts, eps, keys, _, _ = kinematic
  with pytest.raises(TaskError, match="start_lanes"):
    Q.queued_rollout(ts, P.oracle_policy(ts), R.KinematicExecutor(), eps, None, keys, 9,
                     num_envs=3, start_lanes=4)


def test_lockstep_runner_stops_early_and_skips_padding(kinematic):
  """make_runner(queue=1): one request per slot (no refills), env b runs row b; the Records equal
  the scan's, and rows past `count` are not run."""
  ts, eps, keys, ref, _ = kinematic
  pol = stuck_on_visual_manipulation(ts)
  lock = Q.make_runner(ts, pol, R.KinematicExecutor(), num_envs=9, queue=1,
                       include_oracle_goals=True)
  assert_same_records(lock(eps, None, keys, 9), ref)
  part = lock(eps, None, keys, 5)
  assert_same_records(part, jax.tree.map(lambda x: np.asarray(x)[:5], ref), rows=np.arange(5))
  assert not np.asarray(part.acted)[5:].any() and (np.asarray(part.steps)[5:] == 0).all()
