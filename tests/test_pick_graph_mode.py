"""benchmarks.pick_graph_mode: the fastest stream probe of this lease wins, else lockstep."""
from benchmarks import pick_graph_mode as PG
from benchmarks import results


def _row(path, value, mode="stream", graph="jax", metric=PG.METRIC, lanes=4, rounds=False):
  cfg = {"mode": mode, "graph_mode": graph, "lanes": lanes}
  if rounds:
    cfg["rounds"] = True
  results.append("primitives", metric, value, "primitives/s", backend="warp", num_envs=8,
                 config=cfg, path=str(path))


def test_fastest_stream_probe_after_since_wins(tmp_path, capsys):
  csv = tmp_path / "r.csv"
  _row(csv, 9000.0, graph="warp")  # an earlier lease: ignored with --since
  since = len(csv.read_text().splitlines())
  _row(csv, 10.0, graph="none")
  _row(csv, 50.0, graph="jax", lanes=8)
  _row(csv, 40.0, graph="none", lanes=8, rounds=True)
  _row(csv, 99.0, graph="warp", mode="lockstep")  # not a stream probe
  _row(csv, 70.0, graph="warp", metric="pick_place success (all types)")
  capsys.readouterr()
  assert PG.main(["--csv", str(csv), "--since", str(since)]) == 0
  assert capsys.readouterr().out.split() == ["jax", "stream", "8", "0"]
  PG.main(["--csv", str(csv)])
  assert capsys.readouterr().out.split() == ["warp", "stream", "4", "0"]


def test_no_finished_stream_probe_means_lockstep(tmp_path, capsys):
  csv = tmp_path / "r.csv"
  _row(csv, 5.0, mode="lockstep")
  since = len(csv.read_text().splitlines())
  capsys.readouterr()
  PG.main(["--csv", str(csv), "--since", str(since)])
  assert capsys.readouterr().out.split() == ["auto", "lockstep", "auto", "0"]
  assert PG.choose([]) == ("auto", "lockstep", "auto", "0")


def test_a_rounds_probe_that_wins_says_so(tmp_path, capsys):
  csv = tmp_path / "r.csv"
  _row(csv, 10.0, graph="warp_staged_ex")
  _row(csv, 30.0, graph="auto", lanes=8, rounds=True)
  capsys.readouterr()
  PG.main(["--csv", str(csv)])
  assert capsys.readouterr().out.split() == ["auto", "stream", "8", "1"]
