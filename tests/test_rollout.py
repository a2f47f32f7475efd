"""The shared rollout: a mixed-task batch in ONE compiled program (oracle on some tasks, a stuck
policy on others, so success, the step limit and the spatula path are all exercised), and a
randomly initialised VIMA agent (tiny config) end to end through the same rollout, seeing rendered
observations (CPU renderer) and a tokenised, rendered prompt. Executor: kinematic (no physics)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimajax import policy as P
from vimajax import rollout as R
from vimajax.tasks import TaskError, episode_key
from stuck_policy import stuck_on_visual_manipulation  # tests/stuck_policy.py

MIXED = ("visual_manipulation", "rotate", "sweep_without_exceeding")


@pytest.fixture(scope="module")
def taskset():
  return R.TaskSet(MIXED, "L1")


@pytest.fixture(scope="module")
def sampler(taskset):
  return R.make_sampler(taskset)


def _episodes(ts, sampler, names, offset=0):
  tids = jnp.asarray([ts.task_id(n) for n in names], jnp.int32)
  keys = jnp.stack([episode_key(n, "L1", offset + i) for i, n in enumerate(names)])
  eps = sampler(keys, tids)
  assert np.asarray(eps.ok).all()
  return eps, keys


def test_taskset_limits_and_errors(taskset):
  # eval limit = oracle_max_steps + 2 bonus steps (vima-bench §6.8)
  assert taskset.limits.tolist() == [5, 5, 10] and taskset.max_steps == 10
  gen = R.TaskSet(MIXED, "L1", bonus_steps=0, construction_limit=False)
  assert gen.limits.tolist() == [3, 3, 8]
  fm = R.TaskSet(["follow_motion"], "L4")
  assert fm.limits.tolist() == [6]  # 4 at construction + 2 (VIMA reads it before reset)
  with pytest.raises(TaskError, match="valid tasks"):
    R.TaskSet(["stack_blocks"], "L1")
  with pytest.raises(TaskError, match="not all in the set"):
    taskset.check_ids([taskset.task_id("rotate"), 3])


def test_mixed_batch_one_program(taskset, sampler):
  traces = []
  run = R.make_rollout(taskset, stuck_on_visual_manipulation(taskset, traces), R.KinematicExecutor())
  names = ["visual_manipulation", "rotate", "sweep_without_exceeding", "rotate"]
  eps, keys = _episodes(taskset, sampler, names)
  rec = jax.device_get(run(eps, None, keys))
  assert len(traces) == 1
  # rotate and the sweep: solved by the oracle; the stuck env runs into its limit of 5.
  np.testing.assert_array_equal(rec.final_success, [False, True, True, True])
  np.testing.assert_array_equal(rec.truncated, [True, False, False, False])
  assert rec.steps[0] == 5 and rec.limit.tolist() == [5, 5, 10, 5]
  assert rec.steps[1] == rec.steps[3] == 1 and 1 <= rec.steps[2] <= 8
  assert rec.acted.shape == (4, 10) and (rec.acted.sum(1) == rec.steps).all()
  assert not rec.final_failure.any()
  # poses freeze once done; the stuck env never moved anything
  np.testing.assert_array_equal(rec.obj_pos[0, 0], rec.obj_pos[0, -1])
  np.testing.assert_array_equal(rec.obj_pos[1, 1], rec.obj_pos[1, -1])
  assert np.isfinite(rec.obj_pos).all()
  # a different mix (other tasks per env, other seeds) reuses the same compiled program
  eps2, keys2 = _episodes(taskset, sampler, ["sweep_without_exceeding", "visual_manipulation",
                                             "visual_manipulation", "rotate"], offset=10)
  rec2 = jax.device_get(run(eps2, None, keys2))
  assert len(traces) == 1 and run._cache_size() == 1
  np.testing.assert_array_equal(rec2.final_success, [True, False, False, True])
  # deterministic
  rec3 = jax.device_get(run(eps2, None, keys2))
  np.testing.assert_array_equal(rec2.action.pose1_position, rec3.action.pose1_position)


# --------------------------------------------------------------------------- learned agent
def _tiny_agent():
  import models
  from models.bert import BertConfig, BertEncoder
  cfg = models.get_config("vima", "2M", embed_dim=32, n_layers=1, xattn_heads=2, sattn_heads=2,
                          vit_width=32, vit_layers=1, vit_heads=2, vit_output_dim=32,
                          bbox_hidden=32, action_hidden=32, head_hidden=32, max_prompt_len=48)
  lm = BertEncoder(BertConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                              intermediate_size=64))
  return models.make_model(cfg, lm)


def _random_params(model, example, seed=0):
  """Random weights of the model's parameter shapes (eval_shape: no init compile), N(0, 0.05)."""
  shapes = jax.eval_shape(lambda: model.init({"params": jax.random.PRNGKey(0),
                                              "dropout": jax.random.PRNGKey(1)}, example,
                                             deterministic=True)["params"])
  rng = np.random.default_rng(seed)
  return jax.tree.map(lambda s: jnp.asarray(0.05 * rng.standard_normal(s.shape), s.dtype), shapes)


def test_random_agent_end_to_end(taskset, sampler):
  import models
  from train.input_pipeline import tokenizer_for
  from vimajax.world import World, WorldConfig
  ts = taskset
  eps, keys = _episodes(ts, sampler, ["visual_manipulation", "rotate"], offset=20)
  obs = P.CpuObserver(World(WorldConfig()), obs_slots=9)
  try:
    prompts = P.build_prompts(eps, ts, tokenizer_for("minilm"), obs, max_items=32, prompt_slots=8)
    # the prompt: words and 2 images, each image's object visible in both views
    assert (prompts.item_type == 2).sum(1).tolist() == [2, 1]
    assert prompts.images.obj_mask[0, :2].sum() == 4 and prompts.images.obj_mask[1, 0].sum() == 2
    prompts = jax.tree.map(jnp.asarray, prompts)
    model = _tiny_agent()
    like = obs.like()
    example = models.Batch(
        prompt=models.Prompt(prompts.item_type[:1], prompts.word[:1], prompts.image[:1],
                             jax.tree.map(lambda x: x[:1], prompts.images)),
        obs=jax.tree.map(lambda x: x[None, None], like), ee=jnp.zeros((1, 1), jnp.int32),
        actions=jnp.zeros((1, 1, 12), jnp.int32), step_mask=jnp.ones((1, 1), bool))
    params = _random_params(model, example)
    agent = P.model_policy(model, params, like, ts.max_steps)
    run = R.make_rollout(ts, agent, R.KinematicExecutor(), observer=obs)
    rec = jax.device_get(run(eps, prompts, keys))
    rec2 = jax.device_get(run(eps, prompts, keys))
    # the episode queue gives the same episodes (images, prompts and the agent's carry follow each
    # request): two slots, one start lane; the third request (episode 0 again) starts in the loop,
    # its carry computed for that lane alone and scattered into its slot
    from vimajax.rollout_queue import make_queued_rollout
    rows = np.asarray([0, 1, 0])
    take = lambda t: jax.tree.map(lambda x: x[rows], t)
    lrun = make_queued_rollout(ts, agent, R.KinematicExecutor(), num_envs=2, observer=obs,
                               start_lanes=1)
    lrec = jax.device_get(lrun(take(eps), take(prompts), keys[rows], 3))
  finally:
    obs.close()
  assert run._cache_size() == 1
  assert ((rec.steps >= 1) & (rec.steps <= 5)).all()
  assert (rec.truncated == (~rec.final_success & ~rec.final_failure)).all()
  a = rec.action
  for x in (a.pose0_position, a.pose1_position):
    assert np.isfinite(x).all() and (x[..., 0] >= 0.25).all() and (x[..., 0] <= 0.75).all()
  np.testing.assert_array_equal(a.pose0_position, rec2.action.pose0_position)  # argmax: deterministic
  for f in ("acted", "success", "failure", "obj_pos", "steps", "final_success", "truncated"):
    np.testing.assert_array_equal(getattr(lrec, f), np.asarray(getattr(rec, f))[rows], err_msg=f)
  acted = np.asarray(rec.acted)
  np.testing.assert_array_equal(lrec.action.pose1_position[acted[rows]],
                                a.pose1_position[rows][acted[rows]])


def test_grouped_sampler_gives_the_mixed_episodes(taskset, sampler):
  """make_sampler(grouped=True): each task's envs through its own program, back in request order
  (the GPU batches' path, from GROUPED_MIN_BATCH envs) -- the mixed sampler's episodes, bit for bit."""
  names = ["rotate", "sweep_without_exceeding", "rotate", "visual_manipulation", "rotate"]
  tids = jnp.asarray([taskset.task_id(n) for n in names], jnp.int32)
  keys = jnp.stack([episode_key(n, "L1", 40 + i) for i, n in enumerate(names)])
  want = sampler(keys, tids)  # 5 envs: below GROUPED_MIN_BATCH, the mixed program
  got = R.make_sampler(taskset, grouped=True)(keys, tids)
  # chunk=1: rotate's three envs in three calls of one (sim_source's fixed-size calls)
  chunked = R.make_sampler(taskset, grouped=True, chunk=1)(keys, tids)
  for a, b, c in zip(jax.tree.leaves(want), jax.tree.leaves(got), jax.tree.leaves(chunked)):
    assert a.dtype == b.dtype == c.dtype and a.shape == b.shape == c.shape
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
  assert np.asarray(got.task_id).tolist() == np.asarray(tids).tolist()
  with pytest.raises(ValueError, match="chunk"):
    R.make_sampler(taskset, grouped=True, chunk=0)
