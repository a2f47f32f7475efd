"""Real-run support in training (CPU, tiny): a wall-time budget (`max_train_seconds`) that ends
with an evaluation and a checkpoint, training on the committed shards of an interrupted
generation (`allow_incomplete_dataset`), and the small-file report of train/report.py."""
from __future__ import annotations

import csv
import json

import jax
import pytest

# Before the CPU client starts: synchronous dispatch (see train_lib on the jaxlib 0.10 CPU hang).
jax.config.update("jax_cpu_enable_async_dispatch", False)

import tiny_train  # noqa: E402  (tests/tiny_train.py)
from train_fixtures import RECIPE  # noqa: E402

pytestmark = pytest.mark.timeout(900)
TASKS = "visual_manipulation,rotate"



@pytest.fixture(scope="module")
def interrupted(tmp_path_factory):
  """A synthetic dataset of 3 shards of 4 episodes whose manifest says generation stopped after
  the first 2 shards (what a killed vimajax.gen leaves)."""
  from vimajax.data import store
  from vimajax.gen import generate
  root = tmp_path_factory.mktemp("bcdata") / "cut"
  generate(root, tasks=TASKS, episodes_per_task=6, source="synthetic", progress=False,
           shard_size=4, log=lambda *_: None)
  man = store.read_manifest(root)
  assert len(man["shards"]) == 3
  man["shards"], man["complete"] = man["shards"][:2], False
  store.write_json_atomic(root / store.MANIFEST, man)
  return str(root)


def tiny_config(dataset, **kw):
  # test_train's recipe: after tests/test_train.py the train step is a cache hit
  defaults = dict(val_fraction=0.25, log_every=1, **RECIPE)
  return tiny_train.tiny_config(dataset, **{**defaults, **kw})


def test_incomplete_dataset_needs_the_flag(interrupted, tmp_path):
  from train import train_lib
  with pytest.raises(FileNotFoundError, match="incomplete"):
    train_lib.resolve_dataset(tiny_config(interrupted), log=lambda *_: None)
  logs = []
  assert train_lib.resolve_dataset(tiny_config(interrupted, allow_incomplete_dataset=True),
                                   log=logs.append) == interrupted
  assert any("8 committed episodes" in m for m in logs), logs


@pytest.fixture(scope="module")
def budget_run(interrupted, tmp_path_factory):
  from train import train_lib
  wd = tmp_path_factory.mktemp("budget")
  logs = []
  c = tiny_config(interrupted, allow_incomplete_dataset=True, num_train_steps=50,
                  max_train_seconds=1e-6)
  return train_lib.train_and_evaluate(c, wd, log=logs.append), wd, logs


def test_wall_budget_stops_with_eval_and_checkpoint(budget_run):
  summary, wd, logs = budget_run
  assert summary["step"] == 1  # the budget is spent before the first step ends
  assert summary["final_eval"] is not None and 0 <= summary["final_eval"]["acc/mean"] <= 1
  assert any("max_train_seconds" in m for m in logs), logs
  assert any("6 train / 2 val episodes" in m for m in logs), logs  # 8 committed of 12
  import orbax.checkpoint as ocp
  assert ocp.CheckpointManager((wd / "checkpoints" / "latest").absolute()).latest_step() == 1
  assert summary["wall_s"] > 0


def test_report_files(budget_run, interrupted, tmp_path):
  from train import report
  _, wd, _ = budget_run
  phases = tmp_path / "phases.tsv"
  phases.write_text("gen\t12\t0\ntrain\t34\t0\n")
  r = report.build(wd, interrupted, phases, tmp_path / "out", eval_dir=tmp_path / "none")
  out = tmp_path / "out"
  assert {p.name for p in out.iterdir()} == {"real_run.json", "val_curve.csv", "val_curve.png"}
  saved = json.loads((out / "real_run.json").read_text())
  assert saved["phases"] == [{"phase": "gen", "seconds": 12.0, "status": 0},
                             {"phase": "train", "seconds": 34.0, "status": 0}]
  assert saved["dataset"]["episodes"] == 8 and saved["dataset"]["complete"] is False
  assert saved["train"]["step"] == 1 and saved["device"]["platform"] == "cpu"
  rows = list(csv.DictReader((out / "val_curve.csv").open()))
  assert [int(x["step"]) for x in rows] == [1]
  assert abs(float(rows[0]["val_acc"]) - summary_acc(wd)) < 1e-9
  assert r["val_curve"][0]["step"] == 1


def summary_acc(wd):
  return json.loads((wd / "summary.json").read_text())["final_eval"]["acc/mean"]
