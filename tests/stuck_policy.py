"""Shared by tests/test_rollout.py and tests/test_rollout_queue.py: a policy that is the oracle on
every task but visual_manipulation, where it picks empty table (stuck until the step limit)."""
import jax
import jax.numpy as jnp

from vimajax import policy as P
from vimajax.tasks.base import Action


def stuck_on_visual_manipulation(ts, traces=None):
  """The oracle of TaskSet ts, stuck on visual_manipulation; `traces` (a list) gets an entry each
  time `act` is traced."""
  oracle = P.oracle_policy(ts)
  stuck_id = ts.task_id("visual_manipulation")

  def act(carry, obs, key):
    if traces is not None:
      traces.append(1)  # runs at trace time only
    carry, a = oracle.act(carry, obs, key)
    ident = jnp.array([0.0, 0.0, 0.0, 1.0])
    none = Action(jnp.array([0.25, -0.5]), ident, jnp.array([0.25, -0.5]), ident)
    stuck = carry.task_id == stuck_id
    return carry, jax.tree.map(lambda x, y: jnp.where(stuck, x, y), none, a)

  return P.Policy("stuck_on_visual_manipulation", oracle.init_carry, act)
