"""The VIMA-Bench-compatible API (vima-bench §8-§9), tested as a client written against §9's
documented interface only: make, reset, prompt, prompt_assets, step with action dicts, info flags.

Executor: kinematic (the idealised executor) by default. Every task runs an oracle episode to
success; 3 representative tasks (suction, spatula, a scene prompt) run by default, the other 14 are
marked slow (about 15-45 s each, mostly compilation). `test_oracle_client_succeeds_physics` runs
the same client with the MJX physics primitives (`executor="physics"`), every task slow-marked
(one MJX compile per task, minutes each on a 2-core CPU); it prints one `PHYSICS` line per task.
"""
import re
import time

import numpy as np
import pytest

from vimajax import env as E
from vimajax.tasks import ALL_TASKS

FAST = ("visual_manipulation", "sweep_without_exceeding", "follow_order")
TRAIN = E.PARTITION_TO_SPECS["train"]["visual_manipulation"]  # one compiled program for the tests
KEYS = ("pose0_position", "pose0_rotation", "pose1_position", "pose1_rotation")


def _check_obs(obs, ee, modalities=("rgb", "segm")):
  assert list(obs) == list(modalities) + ["ee"]
  assert isinstance(obs["ee"], int) and obs["ee"] == ee
  for v in ("front", "top"):
    if "rgb" in modalities:
      assert obs["rgb"][v].shape == (3, 128, 256) and obs["rgb"][v].dtype == np.uint8
    if "segm" in modalities:
      assert obs["segm"][v].shape == (128, 256) and obs["segm"][v].dtype == np.uint8


def _check_assets(prompt, assets):
  names = set(re.findall(r"\{([^}]+)\}", prompt))
  assert names == set(assets), (prompt, list(assets))
  for name, a in assets.items():
    assert set(a) == {"rgb", "segm", "placeholder_type"}
    assert a["placeholder_type"] in ("object", "scene")
    for v in ("front", "top"):
      assert a["rgb"][v].shape == (3, 128, 256) and a["rgb"][v].dtype == np.uint8
      assert a["segm"][v].shape == (128, 256) and a["segm"][v].dtype == np.uint8
    info = a["segm"]["obj_info"]
    if a["placeholder_type"] == "object":
      assert info["obj_id"] == 0 and isinstance(info["obj_name"], str)
      ids = set(np.unique(a["segm"]["top"]).tolist())
      assert ids <= {0, 255} and 0 in ids, (name, ids)  # §2.5: object 0, background 255
      white = a["rgb"]["top"][:, a["segm"]["top"] == 255]
      assert (white == 255).all()  # §8.3 white background
    else:
      assert [d["obj_id"] for d in info] == list(range(2, 2 + len(info)))
      ids = set(np.unique(a["segm"]["top"]).tolist())
      assert ids <= {0, 1, 255} | {d["obj_id"] for d in info}


def _client_episode(task, executor="kinematic"):
  """A VIMA-Bench client: only the documented §9 interface."""
  env = E.make(task, task_kwargs=E.PARTITION_TO_SPECS["train"].get(task)
               or E.PARTITION_TO_SPECS["test"]["novel_task_generalization"][task],
               seed=7, executor=executor)
  max_steps = env.task.oracle_max_steps
  env.seed(7)
  for _ in range(10):  # VIMA harnesses retry a failed sampling (ValueError; the stream moves on)
    try:
      obs = env.reset()
      break
    except ValueError:
      continue
  meta = env.meta_info
  ee = 1 if meta["end_effector_type"] == "spatula" else 0
  _check_obs(obs, ee)
  _check_assets(env.prompt, env.prompt_assets)
  first = 4 if ee else 5
  ids = sorted(meta["obj_id_to_info"])
  assert ids == list(range(first, first + meta["n_objects"]))
  assert meta["robot_components"] == ([2, 3] if ee else [2, 3, 4])
  seen = set(np.unique(obs["segm"]["top"]).tolist())
  assert seen <= {0, 1, 255} | set(ids) and len(seen & set(ids)) >= 1
  oracle = env.task.oracle(env)
  info = None
  for n in range(1, env.task.oracle_max_steps + 3):
    a = oracle.act(obs)
    a = {k: np.asarray(a[k], np.float32) for k in KEYS}
    obs, reward, done, info = env.step(a)
    assert reward == 0.0 and info["prompt"] == env.prompt
    _check_obs(obs, ee)
    if done:
      break
  outcome = ("success" if info["success"] else "failure" if info["failure"] else
             "primitive failed (timeout)" if done else "step limit")
  return env, max_steps, info, f"{outcome} after {n} steps"


@pytest.mark.parametrize("task", [pytest.param(t, marks=() if t in FAST else pytest.mark.slow)
                                  for t in ALL_TASKS])
def test_oracle_client_succeeds(task):
  env, max_steps, info, _ = _client_episode(task)
  assert info["success"] and not info["failure"], (task, env.prompt)
  assert max_steps == env.task.oracle_max_steps or task == "follow_motion"


@pytest.mark.slow
@pytest.mark.parametrize("task", ALL_TASKS)
def test_oracle_client_succeeds_physics(task):
  t0 = time.time()
  env, _, info, outcome = _client_episode(task, executor="physics")
  assert env.executor == "physics"
  print(f"\nPHYSICS {task}: {outcome}, wall {time.time() - t0:.0f} s, prompt {env.prompt!r}")
  assert info["success"] and not info["failure"], (task, env.prompt)


@pytest.fixture(scope="module")
def env():
  e = E.make("visual_manipulation", task_kwargs=TRAIN, seed=3, executor="kinematic")
  e.reset()
  return e


def _good(env):
  return {k: np.asarray(v, np.float32) for k, v in env.oracle_action().items()}


@pytest.mark.parametrize("bad, match", [
    (lambda a: {k: v for k, v in a.items() if k != "pose1_rotation"}, "missing .*pose1_rotation"),
    (lambda a: {**a, "extra": np.zeros(2, np.float32)}, "unexpected .*extra"),
    (lambda a: {**a, "pose0_position": np.zeros(3, np.float32)}, r"shape \(2,\)"),
    (lambda a: {**a, "pose0_rotation": a["pose0_rotation"].astype(np.float64)}, "float64"),
    (lambda a: {**a, "pose1_position": np.float32([2.0, 0.0])}, "outside the bounds"),
    (lambda a: [1, 2], "a dict"),
])
def test_bad_action_is_a_clear_error(env, bad, match):
  with pytest.raises(E.ActionError, match=match):
    env.step(bad(_good(env)))


def test_lists_are_converted_and_none_is_no_motion(env):
  e = E.make("visual_manipulation", task_kwargs=TRAIN, seed=3, executor="kinematic")
  obs0 = e.reset()
  obs1, r, done, info = e.step(None)
  np.testing.assert_array_equal(obs0["segm"]["top"], obs1["segm"]["top"])
  assert not done and not info["success"]
  a = {k: v.tolist() for k, v in e.oracle_action().items()}
  _, _, done, info = e.step(a)
  assert done and info["success"]


def test_determinism_and_seeds():
  a = E.make("visual_manipulation", task_kwargs=TRAIN, seed=11, executor="kinematic")
  b = E.make("visual_manipulation", task_kwargs=TRAIN, seed=11, executor="kinematic")
  oa, ob = a.reset(), b.reset()
  np.testing.assert_array_equal(oa["rgb"]["top"], ob["rgb"]["top"])
  assert a.prompt_assets.keys() == b.prompt_assets.keys() and a.meta_info["seed"] == 11
  oa2 = a.reset()  # the stream moves on: another episode
  assert not np.array_equal(oa["rgb"]["top"], oa2["rgb"]["top"])
  a.seed(11)
  np.testing.assert_array_equal(a.reset()["rgb"]["top"], oa["rgb"]["top"])


def test_modalities_meta_and_errors():
  e = E.make("visual_manipulation", modalities=["rgb"], task_kwargs=TRAIN, seed=3,
             executor="kinematic")
  obs = e.reset()
  _check_obs(obs, 0, ("rgb",))
  m = e.meta_info
  assert m["difficulty"] == "easy" and m["views"] == ["front", "top"] and m["modalities"] == ["rgb"]
  assert m["action_bounds"]["low"].dtype == np.float32
  np.testing.assert_allclose(m["action_bounds"]["high"], [0.75, 0.5])
  info = next(iter(m["obj_id_to_info"].values()))
  assert {"obj_name", "obj_symmetry", "obj_profile", "texture_name",
          "texture_color_value"} <= set(info)
  assert sorted(e.obj_ids["fixed"] + e.obj_ids["rigid"]) == sorted(m["obj_id_to_info"])
  with pytest.raises(E.UnknownTaskError, match="valid tasks: visual_manipulation"):
    E.make("stack_blocks")
  with pytest.raises(E.EnvError, match="depth"):
    E.make("visual_manipulation", modalities=["depth"])
  with pytest.raises(E.UnknownPartitionError, match="placement_generalization"):
    E.partition_kwargs("L5", "rotate")
  with pytest.raises(E.EnvError, match="unknown executor"):
    E.make("rotate", executor="teleport")
  assert E.make("instruction_following/rotate", executor="kinematic").task_name == "rotate"


def test_partitions_match_vima():
  assert E.ALL_PARTITIONS == ("placement_generalization", "combinatorial_generalization",
                              "novel_object_generalization", "novel_task_generalization")
  assert len(E.PARTITION_TO_SPECS["train"]) == 13
  assert set(E.PARTITION_TO_SPECS["test"]["novel_task_generalization"]) == {
      "sweep_without_touching", "novel_adj_and_noun", "follow_motion", "same_texture"}
  assert "sweep_without_exceeding" not in E.PARTITION_TO_SPECS["test"][
      "novel_object_generalization"]
  assert E.PARTITION_TO_SPECS["test"]["placement_generalization"] == E.PARTITION_TO_SPECS["train"]
  l2 = E.PARTITION_TO_SPECS["test"]["combinatorial_generalization"]["visual_manipulation"]
  tr = E.PARTITION_TO_SPECS["train"]["visual_manipulation"]
  assert l2["possible_dragged_obj_texture"] == tr["possible_base_obj_texture"]


def test_batch_has_leading_axis_and_matches_single():
  b = E.make_batch("visual_manipulation", 2, task_kwargs=TRAIN, seed=3, executor="kinematic")
  obs = b.reset()
  assert obs["rgb"]["front"].shape == (2, 3, 128, 256) and obs["segm"]["top"].shape == (2, 128, 256)
  assert obs["ee"].tolist() == [0, 0] and len(b.prompt) == 2 and len(b.prompt_assets) == 2
  a = b.oracle_action()
  assert a["pose0_position"].shape == (2, 2)
  obs2, r, done, info = b.step(a)
  assert r.shape == (2,) and done.tolist() == [True, True] and info["success"].tolist() == [1, 1]
  with pytest.raises(E.ActionError, match=r"shape \(2, 2\)"):
    b.step({k: v[0] for k, v in a.items()})
  # env 0 of the batch is the single env with the same seed
  s = E.make("visual_manipulation", task_kwargs=TRAIN, seed=3, executor="kinematic")
  np.testing.assert_array_equal(s.reset()["rgb"]["top"], obs["rgb"]["top"][0])
