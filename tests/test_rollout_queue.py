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
from vimajax.tasks.base import Action

TASKS = ("visual_manipulation", "rearrange_then_restore", "sweep_without_exceeding")


def _episodes(ts, names, offset=0):
  tids = jnp.asarray([ts.task_id(n) for n in names], jnp.int32)
  keys = jnp.stack([episode_key(n, "train", offset + i) for i, n in enumerate(names)])
  eps = R.make_sampler(ts)(keys, tids)
  assert np.asarray(eps.ok).all()
  return eps, jax.vmap(lambda k: jax.random.fold_in(k, 7))(keys)


def _stuck_on_first_task(ts):
  """The oracle, except on visual_manipulation: a pick of empty table (runs to the step limit)."""
  oracle = P.oracle_policy(ts)
  stuck_id = ts.task_id("visual_manipulation")

  def act(carry, obs, key):
    carry, a = oracle.act(carry, obs, key)
    ident = jnp.array([0.0, 0.0, 0.0, 1.0])
    none = Action(jnp.array([0.25, -0.5]), ident, jnp.array([0.25, -0.5]), ident)
    stuck = carry.task_id == stuck_id
    return carry, jax.tree.map(lambda x, y: jnp.where(stuck, x, y), none, a)

  return P.Policy("stuck_first", oracle.init_carry, act)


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
  pol = _stuck_on_first_task(ts)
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
  order = Q.claim_order(ts, np.asarray(eps.task_id))
  assert np.asarray(ts.limits)[np.asarray(ts.branch_of)[np.asarray(eps.task_id)[order]]].tolist() \
      == sorted(np.asarray(ref.limit).tolist(), reverse=True)
  for o in (order, np.arange(9)[::-1].astype(np.int32)):
    assert_same_records(run(eps, None, keys, o, 9), ref)


def test_padding_rows_stay_empty(kinematic):
  ts, eps, keys, ref, run = kinematic
  order = np.asarray([4, 0, 7, 2, 5, 1, 3, 6, 8], np.int32)
  q = run(eps, None, keys, order, 5)
  ran = order[:5]
  assert_same_records(q, jax.tree.map(lambda x: np.asarray(x)[ran], ref), rows=ran)
  idle = order[5:]
  assert not np.asarray(q.acted)[idle].any() and (np.asarray(q.steps)[idle] == 0).all()


def test_bad_slot_count(kinematic):
  ts, eps, keys, _, _ = kinematic
  with pytest.raises(TaskError, match="num_envs"):
    Q.queued_rollout(ts, P.oracle_policy(ts), R.KinematicExecutor(), eps, None, keys,
                     np.arange(9), 9, num_envs=10)
