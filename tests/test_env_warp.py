"""The VIMA-Bench env API on the GPU path, run on this CPU: `make_batch(..., backend="warp",
executor="physics")` steps MJX-Warp through the batch-level primitives (`vimajax.rollout.
PhysicsExecutor` -> `primitives.batch_run`), never a per-env loop under vmap (Warp's contact buffer
is shared by the batch).

One mixed batch of 2 envs, a suction task (visual_manipulation) and a spatula task
(sweep_without_exceeding), so both primitives and the end-effector split run in one program.
Checks: the oracle's actions reach success through the real primitives, the objects moved, a step
with no action leaves the world exactly as it was, and the same (tasks, seed) gives the same episode
twice (prompts, images, world state, flags), while another seed gives another one.
"""
import os

os.environ.setdefault("MJX_WARP_ENABLED", "true")

import numpy as np
import pytest

pytest.importorskip("warp")

from vimajax import env as E
from vimajax import layout as L

TASKS = ["visual_manipulation", "sweep_without_exceeding"]
KWARGS = {"visual_manipulation": E.PARTITION_TO_SPECS["train"]["visual_manipulation"],
          "sweep_without_exceeding": E.PARTITION_TO_SPECS["train"]["sweep_without_exceeding"]}
SEED = 3


def _make(seed=SEED):
  return E.make_batch(TASKS, task_kwargs=KWARGS, seed=seed, backend="warp", executor="physics")


def _episode(env):
  """reset, one action-less step, then oracle steps until every env is done. -> record dict."""
  rec = {"obs": [env.reset()], "prompt": list(env.prompt), "qpos": [np.asarray(env._qpos)]}
  obs, _, done, info = env.step(None)
  rec["noop"] = (obs, done, info, np.asarray(env._qpos))
  flags = []
  for _ in range(max(env.oracle_max_steps) + 2):
    obs, r, done, info = env.step(env.oracle_action())
    rec["obs"].append(obs)
    rec["qpos"].append(np.asarray(env._qpos))
    flags.append((done, info["success"], info["failure"], r))
    if done.all():
      break
  rec["flags"] = flags
  return rec


@pytest.fixture(scope="module")
def env():
  return _make()


@pytest.fixture(scope="module")
def episode(env):
  return _episode(env)


def test_env_runs_the_warp_world(env):
  assert env.backend == "warp" and env.executor == "physics"
  w = env._p.world
  assert w.config.impl == "warp" and w.config.num_envs == 2


def test_oracle_reaches_success_through_warp_physics(env, episode):
  done, success, failure, reward = episode["flags"][-1]
  assert success.tolist() == [True, True] and failure.tolist() == [False, False]
  assert done.all() and reward.dtype == np.float32 and not reward.any()
  assert len(episode["flags"]) <= max(env.oracle_max_steps)
  obs = episode["obs"][-1]
  assert obs["ee"].tolist() == [L.SUCTION, L.SPATULA]
  assert obs["rgb"]["top"].shape == (2, 3, 128, 256) and obs["segm"]["front"].dtype == np.uint8
  # the primitives moved objects in both envs (slot positions of qpos, metres)
  slots = np.asarray(env._p.world.ix.slot_qpos)[:, :3]
  moved = np.abs(episode["qpos"][-1][:, slots] - episode["qpos"][0][:, slots]).max(axis=(1, 2))
  assert (moved > 0.02).all(), moved
  assert not np.array_equal(obs["segm"]["top"], episode["obs"][0]["segm"]["top"])


def test_step_without_action_stands_still(episode):
  obs, done, info, qpos = episode["noop"]
  np.testing.assert_array_equal(qpos, episode["qpos"][0])
  np.testing.assert_array_equal(obs["segm"]["top"], episode["obs"][0]["segm"]["top"])
  assert not done.any() and not info["success"].any() and not info["failure"].any()


def test_same_tasks_and_seed_give_the_same_episode(episode):
  again = _episode(_make())  # the compiled programs are shared: no second compile
  assert again["prompt"] == episode["prompt"]
  assert len(again["flags"]) == len(episode["flags"])
  for a, b in zip(again["flags"], episode["flags"]):
    for x, y in zip(a, b):
      np.testing.assert_array_equal(x, y)
  for a, b in zip(again["qpos"], episode["qpos"]):
    np.testing.assert_array_equal(a, b)
  for a, b in zip(again["obs"], episode["obs"]):
    for m in ("rgb", "segm"):
      for v in ("front", "top"):
        np.testing.assert_array_equal(a[m][v], b[m][v])


def test_another_seed_gives_another_episode(episode):
  obs = _make(seed=SEED + 1).reset()
  assert not np.array_equal(obs["rgb"]["top"], episode["obs"][0]["rgb"]["top"])


def test_a_failed_primitive_is_a_timeout_of_that_env_only(env, episode):
  """A NaN action (which `step` itself rejects) fed to the compiled step: the primitive of env 0
  fails before any physics step and is reported as its timeout; env 1, not moved, is untouched."""
  import jax.numpy as jnp
  from vimajax.tasks import base
  env.seed(SEED)
  env.reset()
  qpos0 = np.asarray(env._qpos)
  a = {k: np.stack([np.full_like(v[0], np.nan), v[1]]) for k, v in env.oracle_action().items()}
  act = base.Action(**{k: jnp.asarray(v) for k, v in a.items()})
  es, st, s, f, timeout, qpos = env._p.fn("step", False)(
      env._es, env._ep, env._st, act, jnp.asarray([True, False]))
  assert np.asarray(timeout).tolist() == [True, False]
  assert not np.asarray(s).any() and not np.asarray(f).any()
  np.testing.assert_array_equal(np.asarray(qpos), qpos0)
