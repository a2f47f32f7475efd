"""benchmarks.train's order, deadlines and budget (CPU, `--tiny`): the train step's rows are in
the CSV before the input pipeline is timed, a pipeline that never delivers ends at its deadline
with a "no batch within" row and a closed iterator, no grain worker outlives the timing, and
--max-seconds skips what it cannot hold.

One end-to-end run (the tiny 2M policy, batch 8, 1 warm-up + 2 steps; its train step hits the
persistent compilation cache after the first run); the other tests time iterators only."""
from __future__ import annotations

import argparse
import csv
import json
import multiprocessing
import threading

import jax
import numpy as np
import pytest

# Before the CPU client starts: synchronous dispatch (see train_lib on the jaxlib 0.10 CPU hang).
jax.config.update("jax_cpu_enable_async_dispatch", False)

from benchmarks import train as bt  # noqa: E402
from train_fixtures import synthetic_dataset  # noqa: E402

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  return synthetic_dataset(tmp_path_factory)


class HangingBatches:
  """An iterator whose next() waits until close(), as a worker pool that never starts does;
  at its first next() it notes which benchmarks are in the results CSV already."""

  def __init__(self, results=None):
    self.results, self.seen_at_first_next = results, None
    self.released, self.nexts = threading.Event(), 0

  def __iter__(self):
    return self

  def __next__(self):
    self.nexts += 1
    if self.seen_at_first_next is None and self.results is not None:
      self.seen_at_first_next = [(r["benchmark"], r["metric"]) for r in read_rows(self.results)]
    self.released.wait()
    raise StopIteration  # closed

  def close(self):
    self.released.set()


def read_rows(path):
  with open(path) as f:
    return list(csv.DictReader(f))


def grain_workers():
  return [p for p in multiprocessing.active_children() if p.name.startswith("grain-")]


def test_within_budget_cuts_shares_and_skips():
  assert bt.within_budget(10.0, t_end=100.0, now=50.0) == 10.0  # the share fits
  assert bt.within_budget(10.0, t_end=100.0, now=95.0) == 5.0  # what is left
  assert bt.within_budget(10.0, t_end=100.0, now=100.0) is None  # spent: skip
  assert bt.within_budget(10.0, t_end=100.0, now=98.0, min_fraction=0.25) is None  # 2 < 2.5
  assert bt.within_budget(10.0, t_end=100.0, now=97.0, min_fraction=0.25) == 3.0


def test_time_pipeline_without_a_batch_ends_at_its_deadline_and_closes():
  logs, fake = [], HangingBatches()
  p = bt.time_pipeline(lambda: fake, 0.5, n_skip=3, n_pipe=4, say=logs.append, label="x")
  assert fake.released.is_set() and fake.nexts == 1  # closed through close_batches
  assert p["first_s"] is None and p["timed_out"] and p["timed"] == 0 and p["pipe_s"] is None
  assert any("deadline 0.5 s reached" in m for m in logs), logs
  assert any(m.startswith("x: pipeline closed (0 workers)") for m in logs), logs
  assert not any("still waits" in m or "stuck" in m for m in logs), logs  # the reader ended


class StuckClose(HangingBatches):
  def close(self):  # grain's close, blocked on the queue of a worker terminated mid-batch
    threading.Event().wait()


def test_time_pipeline_goes_on_when_the_close_blocks():
  logs, fake = [], StuckClose()
  p = bt.time_pipeline(lambda: fake, 0.2, n_skip=1, n_pipe=2, say=logs.append, label="x",
                       close_grace_s=0.1)
  try:
    assert p["first_s"] is None and p["timed_out"]
    closed = [m for m in logs if m.startswith("x: pipeline closed (? workers)")]
    assert len(closed) == 1 and "the close is stuck" in closed[0], logs
    assert "its reader thread still waits" in closed[0]
  finally:
    fake.released.set()  # let the reader thread end


def test_time_pipeline_skips_then_times_a_real_iterator(dataset):
  import models
  args = argparse.Namespace(batch=8, t_pad=8, dataset=dataset, workers=0, pretrained_lm=False,
                            lm_path="", attention="softmax", tiny=True)
  cfg = bt.make_config("2M", args)
  spec = bt_spec(cfg, models)
  logs = []
  p = bt.time_pipeline(lambda: bt.pipeline_iterator(dataset, np.arange(8), spec, cfg, args, 8),
                       60.0, n_skip=2, n_pipe=4, say=logs.append, label="2M")
  assert p["error"] is None and not p["timed_out"], (p, logs)
  assert p["skipped"] == 2 and p["timed"] == 4 and len(p["make_s"]) == 6
  assert 0 < p["first_s"] and p["pipe_s"] > 0 and all(m > 0 for m in p["make_s"])
  assert [m.split(" (")[0].split(" after")[0] for m in logs] == [
      "2M: pipeline start", "2M: pipeline first batch", "2M: pipeline end: 6 batches",
      "2M: pipeline closed"]


def bt_spec(cfg, models):
  from train import input_pipeline as ip
  return ip.make_spec(cfg, models.get_config(**cfg.model.to_dict()))


def test_time_pipeline_leaves_no_grain_worker(dataset):
  """A deadline that may end during the worker's start-up or its first batches: either way the
  workers are gone afterwards and the result says what came."""
  import models
  from absl import flags as absl_flags
  if not absl_flags.FLAGS.is_parsed():  # grain's worker processes read absl flags
    absl_flags.FLAGS.mark_as_parsed()
  args = argparse.Namespace(batch=8, t_pad=8, dataset=dataset, workers=1, pretrained_lm=False,
                            lm_path="", attention="softmax", tiny=True)
  cfg = bt.make_config("2M", args)
  spec = bt_spec(cfg, models)
  p = bt.time_pipeline(lambda: bt.pipeline_iterator(dataset, np.arange(8), spec, cfg, args, 40),
                       1.5, n_skip=9, n_pipe=30, say=lambda *_: None, label="2M")
  assert not grain_workers()
  assert p["timed_out"] or p["error"] is None
  assert (p["first_s"] is None) == (not p["make_s"])
  assert p["skipped"] + p["timed"] == len(p["make_s"]) and p["skipped"] <= 9
  assert p["timed"] == 0 or p["skipped"] == 9  # timed only after the batches in flight


def test_max_seconds_spent_skips_the_size(dataset, tmp_path, capsys):
  out = tmp_path / "rows.csv"
  assert bt.main(["--tiny", "--sizes", "2M", "--dataset", dataset, "--results", str(out),
                  "--max-seconds", "0"]) == 0
  assert "2M: skipped, --max-seconds 0 spent" in capsys.readouterr().out
  assert not out.exists()


# slow-marked (38 s of the fresh-clone CI, session 19); the other row tests stay in CI
@pytest.mark.slow
def test_step_rows_are_written_before_a_hanging_pipeline(dataset, tmp_path, capsys, monkeypatch):
  out = tmp_path / "rows.csv"
  fake = HangingBatches(out)
  monkeypatch.setattr(bt, "pipeline_iterator", lambda *a, **k: fake)
  assert bt.main(["--tiny", "--sizes", "2M", "--steps", "2", "--warmup", "1", "--workers", "0",
                  "--dataset", dataset, "--results", str(out), "--max-seconds", "900",
                  "--pipeline-seconds", "2"]) == 0
  step_rows = [("train_bc", m) for m in ("compile_s", "step_s", "samples_per_s")]
  assert fake.seen_at_first_next == step_rows  # in the CSV while the pipeline was being timed
  assert fake.released.is_set()  # closed at the deadline
  rows = read_rows(out)
  assert [(r["benchmark"], r["metric"]) for r in rows] == step_rows + [
      ("input_pipeline", "no_batch_within_s")]
  assert float(rows[-1]["value"]) == 2.0
  conf = json.loads(rows[-1]["config"])
  assert conf["pipeline_startup_s"] is None and conf["pipeline_batches"] == 0
  assert float(rows[1]["value"]) > 0 and json.loads(rows[1]["config"])["timed_steps"] == 2
  text = capsys.readouterr().out
  phases = ["2M: init", "2M dropout=threefry: compiled in", "2M dropout=threefry: timed loop start",
            "2M dropout=threefry: timed loop end (2 steps)", "[train_bc] step_s",
            "2M: pipeline start (deadline 2.0 s", "2M: pipeline end: 0 batches",
            "2M: pipeline closed (0 workers)", "2M: pipeline: no batch within 2.0 s",
            "benchmarks.train done"]
  at = [text.find(s) for s in phases]
  assert -1 not in at and at == sorted(at), dict(zip(phases, at))
  assert "s] 2M: pipeline start" in text  # progress lines carry the elapsed seconds
