"""benchmarks.host_copy end to end on a tiny batch, and its argument check."""
from benchmarks import host_copy


def test_tiny_run_prints_both_variants_and_reuses_the_pool(capsys):
  assert host_copy.main(["--items", "8", "--chunk", "3", "--calls", "3", "--no-record"]) == 0
  out = capsys.readouterr().out
  assert "fresh:" in out and "pooled:" in out
  assert "pool allocations: 2 for 3 calls" in out  # seg + rgb once, then reused


def test_bad_arguments_are_an_error(capsys):
  assert host_copy.main(["--calls", "1", "--no-record"]) == 2
  assert "--calls >= 2" in capsys.readouterr().err
