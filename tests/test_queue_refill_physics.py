"""A refilled slot of the episode queue starts like a first-wave one on MJX-Warp (CPU device).

MJX-Warp keeps ONE contact buffer for all worlds, outside the per-env state. When a slot takes a
new episode, its world is reset, but the buffer used to be kept from the previous step: the new
episode's first control tick then sensed the contacts its world had at the END of the slot's
previous episode. The H100 oracle table of 2026-12-17 lost 87 of 1000 follow_order episodes to it
(refills after a sweep: the blade's contact with a swept block read as 'the suction tip touches
slot 2', so the pick-place welded that object at once from the home pose and threw it).

Here the previous episode is built to end with the tool in contact: a rotate episode whose slot 1
sits at the home tool tip and whose policy stands still (NaN actions). A visual_manipulation
episode must give the same Records whether it runs in the first wave or refills that slot: one
compiled queue, two claim orders."""
import os

os.environ.setdefault("MJX_WARP_ENABLED", "true")

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

pytest.importorskip("warp")

from vimajax import policy as P
from vimajax import rollout as R
from vimajax import rollout_queue as Q
from vimajax.tasks import episode_key
from vimajax.world import World, WorldConfig

TASKS = ("rotate", "visual_manipulation")
TOUCHED = 1  # the rotate slot placed at the tool tip


def frozen_on_rotate(ts):
  """The oracle, except on rotate, where every action is NaN (the primitive rejects it before its
  first physics step: the env stands still until its step limit)."""
  oracle = P.oracle_policy(ts)
  rotate = ts.task_id("rotate")

  def act(carry, obs, key):
    carry, a = oracle.act(carry, obs, key)
    nan = jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), a)
    return carry, jax.tree.map(lambda x, y: jnp.where(carry.task_id == rotate, x, y), nan, a)

  return P.Policy("frozen_on_rotate", oracle.init_carry, act)


def home_tool_tip(world):
  """float [3]: the tool_tip site at the home pose (MuJoCo C kinematics)."""
  d = mujoco.MjData(world.m)
  d.qpos[world.ix.arm_qpos] = world.ix.home_qpos
  mujoco.mj_kinematics(world.m, d)
  return np.asarray(d.site_xpos[world.ix.tool_tip_site], np.float32)


@pytest.fixture(scope="module")
def setup():
  """One MJX-Warp world; a rotate episode with its slot TOUCHED at the home tool tip and a
  visual_manipulation episode (train, attempt 1 of each); their step keys."""
  world = World(WorldConfig(impl="warp", num_envs=1))
  ts = R.TaskSet(TASKS, "train", bonus_steps=0, construction_limit=False)
  keys = jnp.stack([episode_key(t, "train", 1) for t in TASKS])
  eps = R.make_sampler(ts)(keys, jnp.asarray([ts.task_id(t) for t in TASKS], jnp.int32))
  assert np.asarray(eps.ok).all()
  lay = eps.layout
  assert bool(lay.active[0, TOUCHED]) and bool(lay.active[1, TOUCHED])
  pos = lay.pos.at[0, TOUCHED].set(jnp.asarray(home_tool_tip(world)))
  eps = eps.replace(layout=lay.replace(pos=pos))
  return world, ts, eps, jax.vmap(lambda k: jax.random.fold_in(k, 0x5EED))(keys)


def test_select_batch_gives_a_started_world_its_own_contacts(setup):
  """World level: previous state = the rotate reset (the tool touches slot TOUCHED), new = the
  visual_manipulation reset. A taken world reports the new state's contacts, a kept one the
  previous state's."""
  world, _, eps, _ = setup
  one = lambda i: jax.tree.map(lambda x: x[i:i + 1], eps.layout)
  reset = jax.vmap(lambda lay: world.reset(lay, world_id=0))
  contacts = jax.vmap(world.contacts)

  @jax.jit
  def go(prev_layout, new_layout):
    prev, new = reset(prev_layout), reset(new_layout)
    pick = lambda t: contacts(world.select_batch(jnp.asarray([t]), new, prev))
    return contacts(prev), contacts(new), pick(True), pick(False)

  prev, new, taken, kept = jax.device_get(go(one(0), one(1)))
  assert prev[0, 1, 2 + TOUCHED] and not new[0, 1].any()  # tool: touching / free
  np.testing.assert_array_equal(taken, new)
  np.testing.assert_array_equal(kept, prev)


def test_refilled_slot_gives_the_first_wave_records(setup):
  world, ts, eps, keys = setup
  ex = R.PhysicsExecutor(world)
  run = Q.make_queued_rollout(ts, frozen_on_rotate(ts), ex, num_envs=1, include_oracle_goals=True)
  first = jax.device_get(run(eps, None, keys, 2, jnp.asarray([1, 0], jnp.int32)))
  refill = jax.device_get(run(eps, None, keys, 2, jnp.asarray([0, 1], jnp.int32)))
  # the rotate episode stood still (its slot TOUCHED in the tool's contact) to its limit
  assert int(refill.steps[0]) == int(refill.limit[0])
  np.testing.assert_array_equal(refill.obj_pos[0, -1], refill.obj_pos[0, 0])
  assert bool(first.final_success[1])  # the oracle succeeds in the first wave
  for f in ("acted", "success", "failure", "obj_pos", "obj_quat", "final_success",
            "final_failure", "steps"):
    np.testing.assert_array_equal(getattr(refill, f)[1], getattr(first, f)[1], err_msg=f)
  acted = np.asarray(first.acted[1])
  for f in ("pose0_position", "pose1_position"):
    np.testing.assert_array_equal(getattr(refill.action, f)[1][acted],
                                  getattr(first.action, f)[1][acted], err_msg=f)
