"""The simulator episode source (vimajax.sim_source) end to end on CPU with the kinematic executor:
`gen.generate(source="sim")` (gen.SIM_HOOK points at vimajax.sim_source) writes a small dataset of
a suction task (visual_manipulation) and rotate; read back, every field has the schema's shape and
dtype, the prompt is the task's template, every object is visible in the top view at reset, and
the stored continuous actions, replayed on the re-sampled episode through the kinematic executor,
reach success in exactly the stored number of steps."""
import re
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimajax import gen
from vimajax import rollout as R
from vimajax.data import open_dataset, schema
from vimajax.layout import SEG_FIRST_OBJECT
from vimajax.policy import Policy
from vimajax.sim_source import SimSourceError, make_episode_source
from vimajax.tasks import episode_key, get_task
from vimajax.tasks.base import Action

TASKS = ("visual_manipulation", "rotate")
PER_TASK = 2


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  out = tmp_path_factory.mktemp("simds")
  t0 = time.time()
  summary = gen.generate(out, tasks=",".join(TASKS), episodes_per_task=PER_TASK, partition="train",
                         seed=0, num_envs=4, backend="auto", source="sim", shard_size=4,
                         progress=False, log=lambda *a: None)
  wall = time.time() - t0
  print(f"\nsim source: {summary['num_episodes']} episodes in {wall:.1f} s incl. compile; "
        f"this_run {summary['this_run']}")
  return summary, open_dataset(out)


def test_summary_and_fields(dataset):
  summary, ds = dataset
  assert summary["source"] == "sim-kinematic" and not summary["synthetic"]
  assert summary["counts"] == {t: PER_TASK for t in TASKS}
  assert len(ds) == len(TASKS) * PER_TASK
  specs = schema.field_specs(schema.DataConfig())
  for i in range(len(ds)):
    ep = ds.episode(i, trim=False)
    for k, spec in specs.items():
      assert ep[k].shape == spec.shape, (k, ep[k].shape, spec.shape)
      assert ep[k].dtype == np.dtype(spec.dtype), (k, ep[k].dtype, spec.dtype)
    assert ep["success"] and 1 <= ep["num_steps"] <= schema.ORACLE_MAX_STEPS[ep["task"]]
    assert ep["step_success"][ep["num_steps"] - 1] and not ep["step_failure"].any()
    assert ep["ee"] == 0  # both tasks use suction
    n = int(ep["num_steps"])
    # padding beyond the episode stays empty; the frames of the episode are real renders
    assert not ep["rgb"][n + 1:].any() and ep["rgb"][:n + 1].any()
    # the bins are the discretisation of the stored continuous actions
    acts = {k: ep[k] for k in schema.ACTION_KEYS}
    np.testing.assert_array_equal(ep["action_bins"][:n], schema.discretize_actions(acts)[:n])
    for k in ("pose0_rotation", "pose1_rotation"):
      np.testing.assert_allclose(np.linalg.norm(ep[k][:n], axis=-1), 1.0, atol=1e-4)


def _template_regex(task: str, image_names) -> re.Pattern:
  template = get_task(task).module.TEMPLATE
  parts = re.split(r"(\{[^}]+\})", template)
  rx = "".join(p if p[1:-1] in image_names else r".+?" if p.startswith("{") else re.escape(p)
               for p in parts if p)
  return re.compile(rx + "$")


def test_prompt_matches_template_and_assets(dataset):
  _, ds = dataset
  for i in range(len(ds)):
    ep = ds.episode(i)
    names = [schema.PLACEHOLDER_NAMES[a] for a in ep["asset_name"]]
    assert names, "every episode of these tasks has prompt images"
    assert _template_regex(ep["task"], names).match(ep["prompt"]), (ep["task"], ep["prompt"])
    assert [m[1:-1] for m in re.findall(r"\{[^}]+\}", ep["prompt"])] == names
    for a in range(len(names)):
      ids = ep["asset_obj_ids"][a][ep["asset_obj_ids"][a] >= 0]
      assert len(ids) >= 1 and ep["asset_obj_mask"][a, 1].any()  # visible in the asset's top view
      for sid in ids:
        assert (ep["asset_seg"][a, 1] == sid).sum() >= 2


def test_objects_visible_in_top_view(dataset):
  _, ds = dataset
  for i in range(len(ds)):
    ep = ds.episode(i)
    active = np.flatnonzero(ep["obj_active"])
    top0 = ep["seg"][0, 1]
    for s in active:
      assert (top0 == SEG_FIRST_OBJECT + s).sum() >= 2, (ep["task"], s)
    assert ep["obj_mask"][0, 1].sum() == len(active)
    assert ep["n_objects"] == len(active)
    # inactive slots never appear
    for s in np.flatnonzero(~ep["obj_active"]):
      assert not (ep["seg"][:, 1] == SEG_FIRST_OBJECT + s).any()
    # the final frame differs from the first (something was moved or turned)
    assert (ep["seg"][-1, 1] != top0).any()


def _replay_policy():
  def act(actions, obs, key):
    a = Action(*[actions[k][obs.step] for k in schema.ACTION_KEYS])
    return actions, a
  return Policy("replay", lambda episode, prompt: prompt, act)


def test_stored_actions_replay_to_success(dataset):
  _, ds = dataset
  ts = R.TaskSet(TASKS, "train", bonus_steps=0, construction_limit=False)
  eps_all = [ds.episode(i, trim=False) for i in range(len(ds))]
  keys = jnp.stack([episode_key(e["task"], "train", int(e["attempt"]), int(e["seed"]))
                    for e in eps_all])
  tids = jnp.asarray([ts.task_id(e["task"]) for e in eps_all], jnp.int32)
  eps = R.make_sampler(ts)(keys, tids)
  assert np.asarray(eps.ok).all()
  # the re-sampled episodes are the stored ones
  np.testing.assert_array_equal(np.asarray(eps.layout.obj_type),
                                np.stack([e["obj_type"] for e in eps_all]))
  actions = {k: jnp.asarray(np.stack([e[k] for e in eps_all])) for k in schema.ACTION_KEYS}
  roll = R.make_rollout(ts, _replay_policy(), R.KinematicExecutor(), include_oracle_goals=True)
  rec = roll(eps, actions, keys)
  assert np.asarray(rec.final_success).all() and not np.asarray(rec.final_failure).any()
  np.testing.assert_array_equal(np.asarray(rec.steps), [e["num_steps"] for e in eps_all])
  # a wrong action (place back where it was picked) does not succeed
  bad = dict(actions, pose1_position=actions["pose0_position"])
  rec_bad = roll(eps, bad, keys)
  vm = np.asarray(tids) == ts.task_id("visual_manipulation")
  assert not np.asarray(rec_bad.final_success)[vm].any()


def test_deterministic_and_errors():
  src = make_episode_source(schema.DataConfig(), 2, "auto")
  assert src.executor == "kinematic" and src.name == "sim-kinematic"
  reqs = [schema.EpisodeRequest("rotate", "train", 3, 0),
          schema.EpisodeRequest("visual_manipulation", "train", 0, 0)]
  a, b = src.generate(reqs), src.generate(reqs)
  for k in schema.SOURCE_FIELDS:
    np.testing.assert_array_equal(a[k], b[k], err_msg=k)
  assert a["prompt"] == b["prompt"]
  # attempt 0 of visual_manipulation at the train level fails to sample: returned, not raised
  assert a["success"].tolist() == [True, False]
  # the rotate episode alone (a program of one task, fresh source) is the same episode
  c = make_episode_source(schema.DataConfig(), 2, "auto").generate(reqs[:1])
  for k in schema.SOURCE_FIELDS:
    np.testing.assert_array_equal(a[k][:1], c[k], err_msg=k)
  assert c["prompt"] == a["prompt"][:1]
  src.close()
  with pytest.raises(SimSourceError, match="valid: kinematic, physics"):
    make_episode_source(schema.DataConfig(), 2, "auto", executor="ideal")
  with pytest.raises(SimSourceError, match="num_envs"):
    make_episode_source(schema.DataConfig(), 1, "auto").generate(reqs)
