"""Markdown tables of benchmarks/results.csv, for BENCHMARKS.md: the latest row of each figure.

    python -m benchmarks.summary                    # every device
    python -m benchmarks.summary --device H100 --benchmark world,primitives
    python -m benchmarks.summary --csv /path/results.csv   # rows brought back from the GPU host

A figure is (benchmark, metric, backend, num_envs, config, device); when it was measured more
than once, the newest row wins, and the table says how many rows it had.
"""
from __future__ import annotations

import argparse
import csv
import json

from benchmarks.results import RESULTS


def latest(rows: list[dict]) -> list[tuple[dict, int]]:
  """The newest row per figure, in first-seen order, with the number of rows of that figure."""
  best: dict[tuple, dict] = {}
  count: dict[tuple, int] = {}
  for r in rows:
    key = (r["benchmark"], r["metric"], r["backend"], r["num_envs"], r["config"], r["device"])
    count[key] = count.get(key, 0) + 1
    if key not in best or r["time"] >= best[key]["time"]:
      best[key] = r
  return [(best[k], count[k]) for k in best]


def _config(text: str) -> str:
  cfg = json.loads(text or "{}")
  return ", ".join(f"{k}={v}" for k, v in sorted(cfg.items()))


def table(rows: list[dict]) -> str:
  lines = ["| benchmark | metric | value | backend | envs | device | config | rows |",
           "|---|---|---|---|---|---|---|---|"]
  for r, n in latest(rows):
    lines.append(f"| {r['benchmark']} | {r['metric']} | {r['value']} {r['unit']} | {r['backend']} "
                 f"| {r['num_envs']} | {r['device']} | {_config(r['config'])} | {n} |")
  return "\n".join(lines)


def load(path: str, device: str = "", benchmarks: str = "") -> list[dict]:
  with open(path, newline="") as f:
    rows = list(csv.DictReader(f))
  want = {b for b in benchmarks.split(",") if b}
  return [r for r in rows if device in r["device"] and (not want or r["benchmark"] in want)]


if __name__ == "__main__":
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--csv", default=RESULTS)
  ap.add_argument("--device", default="", help="keep rows whose device contains this")
  ap.add_argument("--benchmark", default="", help="comma-separated benchmark names")
  a = ap.parse_args()
  print(table(load(a.csv, a.device, a.benchmark)))
