"""Picks the primitive runner for the rest of a GPU lease from the `primprobe` stage's rows.

    python -m benchmarks.pick_graph_mode --since 592 > /tmp/prim_choice
    # -> "<graph> <mode> <lanes> <rounds>", e.g. "jax stream 656 0"

Reads the `pick_place throughput (all types)` rows that benchmarks/results.csv gained after line
`--since` (the probes of this lease) and prints the CUDA-graph capture mode whose stream run was
fastest, then "stream", that probe's refill lanes and 1 if it refilled in rounds (no cond), else 0.
If no stream probe finished (each is cut off by its time limit), it prints "auto lockstep auto 0":
the lockstep runner, which the H100 has finished before.
"""
from __future__ import annotations

import argparse
import csv
import json

from benchmarks import results

METRIC = "pick_place throughput (all types)"


def choose(rows: list[dict]) -> tuple[str, str, str, str]:
  """(graph mode, runner mode, lanes, rounds "1" | "0") from result rows: the fastest stream
  probe, else lockstep."""
  best = None
  for r in rows:
    cfg = json.loads(r["config"] or "{}")
    if r["benchmark"] != "primitives" or r["metric"] != METRIC or cfg.get("mode") != "stream":
      continue
    if best is None or float(r["value"]) > best[0]:
      best = (float(r["value"]), cfg.get("graph_mode", "auto"), str(cfg.get("lanes", "auto")),
              "1" if cfg.get("rounds") else "0")
  return (best[1], "stream", best[2], best[3]) if best else ("auto", "lockstep", "auto", "0")


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  p.add_argument("--csv", default=results.RESULTS)
  p.add_argument("--since", type=int, default=0, help="rows after this many lines count")
  a = p.parse_args(argv)
  with open(a.csv, newline="") as f:
    lines = f.read().splitlines()
  rows = list(csv.DictReader([lines[0]] + lines[max(a.since, 1):]))
  print(*choose(rows))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
