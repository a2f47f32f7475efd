"""Evaluation protocol: level parsing, truncation rule, tables, the paper's data, variants, and a tiny
oracle protocol run (2 tasks x 4 episodes, kinematic executor) that must score 100%."""
import csv
import json
import time

import jax
import numpy as np
import pytest

from eval import executors, paper, protocol, tables, variants

TINY_TASKS = ["visual_manipulation", "rotate"]


# --------------------------------------------------------------------------- levels
@pytest.mark.parametrize("spec,want", [
    ("L1..L4", ["L1", "L2", "L3", "L4"]), ("L2..L3", ["L2", "L3"]), ("L1,L3", ["L1", "L3"]),
    ("L4", ["L4"]), ("L3,L1,L3", ["L3", "L1"])])
def test_parse_levels(spec, want):
  assert protocol.parse_levels(spec) == want


@pytest.mark.parametrize("spec", ["L5", "L0..L2", "train", "l1", "L1,L9", "", "L3..L1"])
def test_unknown_level_is_an_error(spec):
  with pytest.raises(protocol.ProtocolError) as e:
    protocol.parse_levels(spec)
  if spec not in ("", "L3..L1"):
    assert "L1, L2, L3, L4" in str(e.value)


def test_cli_unknown_level_exit_code(capsys):
  assert protocol.main(["--levels", "L7", "--policy", "oracle"]) == 2
  assert "valid levels: L1, L2, L3, L4" in capsys.readouterr().err


def test_unknown_policy_and_executor():
  with pytest.raises(protocol.ProtocolError, match="valid: oracle, random"):
    protocol.evaluate("L1", policy="teacher", episodes_per_task=1)
  with pytest.raises(protocol.ProtocolError, match="kinematic, physics"):
    protocol.evaluate("L1", executor="pybullet", episodes_per_task=1)
  with pytest.raises(ValueError, match="more_distractors"):
    protocol.evaluate("L1", variant="noisy", episodes_per_task=1)


def test_eval_keys_fixed_and_disjoint_from_training():
  a = np.asarray(jax.random.key_data(protocol.eval_key("rotate", "L1", 3)))
  b = np.asarray(jax.random.key_data(protocol.eval_key("rotate", "L1", 3)))
  np.testing.assert_array_equal(a, b)
  from vimajax.tasks import episode_key
  train = {tuple(np.asarray(episode_key("rotate", "train", i, 0)).tolist()) for i in range(200)}
  evals = {tuple(np.asarray(jax.random.key_data(protocol.eval_key("rotate", lv, i))).tolist())
           for lv in protocol.EVAL_LEVELS for i in range(50)}
  assert len(evals) == 200 and not (train & evals)


# --------------------------------------------------------------------------- truncation, tables
@pytest.mark.parametrize("x,want", [(77.16, 77.1), (99.99, 99.9), (77.1, 77.1), (100.0, 100.0),
                                    (0.0, 0.0), (48.85, 48.8), (12.349, 12.3), (0.09, 0.0)])
def test_truncate1(x, want):
  assert tables.truncate1(x) == want


def test_level_mean_truncates_not_rounds():
  assert tables.level_mean([77.0, 77.5, 76.98]) == 77.1  # mean 77.16
  assert tables.level_mean([100.0, 99.98]) == 99.9  # 99.99
  assert round(sum([77.0, 77.5, 76.98]) / 3, 1) == 77.2  # rounding would differ


def test_paper_level_means_are_truncated_task_means():
  """All 112 cells of §11.1 equal the truncated mean of §11.6 (checks our transcription too)."""
  n = 0
  for lv in paper.LEVELS:
    for m in paper.METHODS:
      for s in paper.SIZES:
        tasks = paper.PER_TASK[lv][m][s]
        assert len(tasks) == len(paper.PER_TASK_COLUMNS[lv])
        assert tables.level_mean(tasks) == paper.LEVEL_MEANS[lv][m][s], (lv, m, s)
        n += 1
  assert n == 112
  assert paper.level_tasks("L3") == tuple(t for t in paper.level_tasks("L1")
                                          if t != "sweep_without_exceeding")
  from vimajax.tasks import PARTITIONS
  for lv in paper.LEVELS:
    assert paper.level_tasks(lv) == tuple(PARTITIONS[lv])


def test_paper_lookup_errors():
  with pytest.raises(paper.PaperError, match="2M, 4M"):
    paper.per_task("L1", "vima", "7B")
  with pytest.raises(paper.PaperError, match="vima, gato"):
    paper.level_mean("L1", "rt1", "2M")


def test_tables_outputs(tmp_path):
  results = {"L1": {"visual_manipulation": dict(success=199, episodes=200, mean_steps=1.0),
                    "rotate": dict(success=150, episodes=200, mean_steps=1.5),
                    "rearrange": dict(success=1, episodes=3, mean_steps=2.0)},
             "L4": {"same_texture": dict(success=191, episodes=200, mean_steps=2.0)}}
  paths = tables.write_tables(results, tmp_path, "vima", "20M", dict(title="unit"))
  md = paths["md"].read_text()
  # 99.5, 75.0, 33.33 -> mean 69.27.. -> 69.2 (truncated); rearrange shows 33.3
  assert "| visual_manipulation | 99.5 | 100.0 | 200 | 1.00 |" in md
  assert "| rearrange | 33.3 | 100.0 | 3 | 2.00 |" in md
  assert "| **mean** | 69.2 | 77.1 |" in md
  assert "| same_texture | 95.5 | 95.5 |" in md
  rows = list(csv.DictReader(paths["csv"].open()))
  assert [r["task"] for r in rows] == ["visual_manipulation", "rotate", "rearrange", "mean",
                                       "same_texture", "mean"]
  js = json.loads(paths["json"].read_text())
  assert js["levels"]["L1"]["rotate"]["success"] == 150 and js["paper_size"] == "20M"
  for lv in ("L1", "L4"):
    assert paths[lv].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --------------------------------------------------------------------------- variants
def test_prompt_variants_deterministic_and_keep_placeholders():
  text = "Put the {dragged_obj_1} into the {base_obj} and then rotate it by 30 degrees."
  k1, k2 = jax.random.PRNGKey(1), jax.random.PRNGKey(2)
  masked = variants.mask_words(text, k1, "[UNK]", prob=0.5)
  assert masked == variants.mask_words(text, k1, "[UNK]", prob=0.5)
  assert "[UNK]" in masked and "{dragged_obj_1}" in masked and "{base_obj}" in masked
  assert masked.count(" ") == text.count(" ") and masked.endswith(".")
  outs = {variants.mask_words(text, jax.random.PRNGKey(i), "[UNK]", 0.5) for i in range(8)}
  assert len(outs) > 1
  sw = variants.swap_words(text, k2, prob=0.2)
  assert sw == variants.swap_words(text, k2, prob=0.2) and sw != text
  strip = lambda t: sorted(t.replace(".", "").split())
  assert strip(sw) == strip(text)  # the same words, reordered
  assert [t for t in sw.split() if t.startswith("{")] == ["{dragged_obj_1}", "{base_obj}"]
  assert variants.prompt_transform(None) is None
  with pytest.raises(ValueError, match="masked_prompt"):
    variants.check_variant("blurred")


def test_masked_prompt_tokenizes_to_unk():
  from train.input_pipeline import tokenizer_for
  tok = tokenizer_for("minilm")
  f = variants.prompt_transform("masked_prompt", "minilm", prob=1.0)
  items = tok.tokenize_prompt(f("Put the {dragged_obj_1} into it.", jax.random.PRNGKey(0)),
                              ["dragged_obj_1"])
  unk = tok._tok.token_to_id("[UNK]")
  words = [i for i in items[1:-1] if not isinstance(i, str)]
  assert "dragged_obj_1" in items and set(words) <= {unk, tok._tok.token_to_id(".")}


def test_more_distractors_config():
  from vimajax.tasks import task_config
  cfg = task_config("scene_understanding", "L1")
  new, field = variants.more_distractors("scene_understanding", cfg)
  assert field == "num_distractor_in_workspace" and new.num_distractor_in_workspace == \
      cfg.num_distractor_in_workspace + 1
  cfg = task_config("visual_manipulation", "L1")  # supports 0 or 1 distractor only
  new, field = variants.more_distractors("visual_manipulation", cfg)
  assert field is None and new == cfg


# --------------------------------------------------------------------------- tiny protocol run
@pytest.fixture(scope="module")
def shared_runner():
  """The oracle's rollout on `rollout_taskset()` (all 17 tasks, every level's step limits) at
  num_envs 4, as `evaluate` builds it for test_tiny_oracle_protocol_run: compiled once here."""
  return protocol.make_level_runner(protocol.rollout_taskset(), protocol.pol.oracle_policy,
                                    num_envs=4, include_oracle_goals=True)


def test_tiny_oracle_protocol_run(tmp_path):
  t0 = time.time()
  s = protocol.evaluate("L1", "oracle", episodes_per_task=4, num_envs=4, out=str(tmp_path),
                        tasks=TINY_TASKS, executor="kinematic", log=print, probe="tick",
                        start_lanes=3)
  wall = time.time() - t0
  print(f"tiny protocol run (2 tasks x 4 episodes, kinematic executor): {wall:.1f} s")
  cells = s["levels"]["L1"]
  assert set(cells) == set(TINY_TASKS)
  for name, c in cells.items():
    assert c["episodes"] == 4 and c["unsampled"] == 0
    assert c["success"] == 4, (name, c)
  assert s["means"]["L1"] == 100.0
  md = (tmp_path / "results.md").read_text()
  assert "| **mean** | 100.0 |" in md and (tmp_path / "L1.png").exists()
  js = json.loads((tmp_path / "results.json").read_text())
  assert js["meta"]["policy"] == "oracle" and js["meta"]["episodes_per_task"] == 4
  # the oracle runs with the oracle-only goals, on the rollout program all levels share
  assert s["meta"]["levels"]["L1"]["include_oracle_goals"] and s["meta"]["shared_rollout"]
  # the time breakdown: lockstep calls of 4 envs, ticks = each call's most steps
  tm = s["meta"]["levels"]["L1"]["time"]
  assert tm["episodes"] == 8 and tm["calls"] == 2 and tm["slot_steps"] == 4 * tm["ticks"]
  assert tm["agent_steps"] == round(sum(c["mean_steps"] * c["episodes"] for c in cells.values()))
  assert tm["agent_steps"] <= tm["slot_steps"] and len(tm["ticks_per_call"]) == 2
  assert js["meta"]["levels"]["L1"]["time"]["ticks"] == tm["ticks"]
  # the tick probe: the world start on all 4 slots, the policy carry on the 3 start lanes
  p = s["meta"]["probe"]
  assert p["batch"] == 4 and p["lanes"] == 3 and set(p["parts"]) == {"start", "init_carry", "act"}
  assert all(v["ms"] > 0 for v in p["parts"].values())


def test_compile_window_counts_its_thread_only():
  """eval.profile: compiles of the window's thread are counted, another thread's are not; nested
  spans count once."""
  import threading
  from eval import profile
  assert profile._union_s([(0.0, 2.0), (0.5, 1.0), (3.0, 4.0)]) == 3.0
  def in_window(x):
    return x * 3 + 0.125

  def in_other_thread(x):
    return x - 7

  w = profile.CompileWindow()
  jax.jit(in_window)(np.ones(5, np.float32))
  t = threading.Thread(target=lambda: jax.jit(in_other_thread)(np.ones(6, np.float32)))
  t.start()
  t.join()
  got = w.summary()
  assert got["count"] >= 1 and got["secs"] > 0 and w.seconds() >= got["secs"]
  assert "jit(in_window)" in got["top"] and "jit(in_other_thread)" not in got["top"]
  assert profile.CompileWindow().summary()["count"] == 0


def test_unknown_probe():
  with pytest.raises(protocol.ProtocolError, match="tick, physics"):
    protocol.evaluate("L1", probe="render", episodes_per_task=1)


def test_oracle_protocol_needs_oracle_goals_on_rearrange(shared_runner):
  """Tasks 04/05 with conflict distractors: the protocol drives the oracle with the oracle-only
  goals included (all succeed); with them skipped the conflict goal stays pending and the oracle
  repeats it until the step limit (the H100 protocol run of 2026-12-14 scored 83% / 73%).
  The included run goes through the shared 17-task program, as `evaluate` runs it (compiled once
  for this module); num_envs 4 everywhere, so the level's sampler compiles once."""
  tasks = ["rearrange", "rearrange_then_restore"]
  factory = lambda ts: protocol.pol.oracle_policy(ts)
  kw = dict(episodes_per_task=8, num_envs=4, tasks=tasks, executor="kinematic")
  runs = {True: protocol.run_level("L1", factory, include_oracle_goals=True, runner=shared_runner,
                                   **kw)[0],
          False: protocol.run_level("L1", factory, include_oracle_goals=False, **kw)[0]}
  for name in tasks:
    assert runs[True][name]["success"] == 8, (name, runs[True][name])
  assert sum(runs[False][n]["success"] for n in tasks) < 16, runs[False]  # conflicts were sampled
  queued, info = protocol.run_level("L1", factory, include_oracle_goals=True, queue=3, **kw)
  assert queued == runs[True] and info["queue"] == 3  # the episode queue: the same episodes


def test_load_checkpoint_roundtrip(tmp_path):
  """A train.bc-style workdir (config.json + orbax checkpoints/latest) loads into model + params."""
  from train.configs import base
  from train.random_run import write_random_run
  _, params = write_random_run(tmp_path, "2M", tiny=True, step=7, scale=1.0)
  ag = protocol.load_checkpoint(tmp_path)
  assert (ag["method"], ag["size"], ag["spec"].obs_slots) == ("vima", "2M", base.make_config("vima", "2M").obs_slots)
  assert all(jax.tree.leaves(jax.tree.map(lambda a, b: bool((np.asarray(a) == np.asarray(b)).all()),
                                          ag["params"], params)))
  with pytest.raises(protocol.ProtocolError, match="config.json"):
    protocol.load_checkpoint(tmp_path / "nothing")


def test_levels_share_one_rollout_program(shared_runner):
  """rollout_taskset: all 17 tasks with every level's step limits, so one compiled rollout serves
  L1-L4; cells through it equal the per-level program's (step keys do not depend on max_steps)."""
  rts = protocol.rollout_taskset()
  assert len(rts.names) == 17 and rts.max_steps == max(
      protocol.level_taskset(lv)[0].max_steps for lv in protocol.EVAL_LEVELS)
  for lv in protocol.EVAL_LEVELS:
    ts, _ = protocol.level_taskset(lv)
    np.testing.assert_array_equal(rts.limits[rts.branch_of[ts.task_ids]], ts.limits)
  factory = protocol.pol.oracle_policy
  for level, tasks in (("L1", ["rotate", "follow_order"]), ("L4", ["same_texture"])):
    kw = dict(episodes_per_task=3, num_envs=4, tasks=tasks, executor="kinematic",
              include_oracle_goals=True)
    own = protocol.run_level(level, factory, **kw)[0]
    assert protocol.run_level(level, factory, runner=shared_runner, **kw)[0] == own, level


def test_levels_are_sampled_first_where_warp_captures_graphs(monkeypatch):
  """MJX-Warp physics on a GPU captures CUDA graphs inside the rollout, and an XLA call from the
  sampling thread during a capture aborts the process (H100, 2026-12-17): there the protocol
  samples every level before the first rollout; elsewhere the worker samples ahead."""
  import types
  world = lambda impl, graph="auto": types.SimpleNamespace(world=types.SimpleNamespace(
      config=types.SimpleNamespace(impl=impl, graph_mode=graph)))
  assert not executors.captures_graphs("kinematic")
  monkeypatch.setattr(protocol.jax, "default_backend", lambda: "gpu")
  monkeypatch.delenv("VIMAJAX_GRAPH_MODE", raising=False)
  assert executors.captures_graphs(world("warp")) and not executors.captures_graphs(world("jax"))
  assert not executors.captures_graphs(world("warp", "none"))
  monkeypatch.setenv("VIMAJAX_GRAPH_MODE", "none")
  assert not executors.captures_graphs(world("warp"))
  monkeypatch.setenv("VIMAJAX_GRAPH_MODE", "warp")
  assert executors.captures_graphs(world("warp"))
  monkeypatch.setattr(protocol.jax, "default_backend", lambda: "cpu")
  assert not executors.captures_graphs(world("warp"))
