"""benchmarks.attention on the CPU (flash kernels interpreted): rows, deviation, bad configs."""
import csv

import pytest

from benchmarks import attention as ba


def test_attention_benchmark_tiny_rows_and_deviation(tmp_path):
  out = tmp_path / "r.csv"
  ba.main(["--batch", "2", "--lq", "40", "--lk", "24", "--heads", "2", "--iters", "1",
           "--configs", "16x16x4,32x16x4", "--results", str(out)])
  rows = list(csv.DictReader(open(out)))
  metrics = [r["metric"] for r in rows]
  for case in ("self", "cross"):
    assert metrics.count(f"{case} softmax fwd+bwd") == 1
    assert metrics.count(f"{case} flash fwd+bwd") == 2
  devs = [float(r["value"]) for r in rows if r["metric"].endswith("max deviation from softmax")]
  assert len(devs) == 4 and max(devs) < 0.05  # bf16 rounding, not a wrong kernel


def test_attention_benchmark_rejects_bad_configs():
  with pytest.raises(ValueError, match="block_q>x<block_k>x<num_warps"):
    ba.parse_configs("64x64")
  assert ba.parse_configs("64x64x4, 128x64x8") == [(64, 64, 4), (128, 64, 8)]
  with pytest.raises(SystemExit):
    ba.main(["--configs", "abc"])
  with pytest.raises(SystemExit):
    ba.main(["--dim", "20"])
