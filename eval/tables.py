"""Result tables of the evaluation protocol: per-task success per level, level means, the paper beside.

Input (`results`): level -> task -> {"success": int, "episodes": int, ...} (what
`eval.protocol.evaluate` returns under "levels"). Rules, as in the paper (vima-policy §9.5, §11):
* a task's success rate is 100 * successes / episodes (exact; with 200 episodes a multiple of 0.5);
* a level mean is the unweighted mean of its task rates, TRUNCATED (not rounded) to one decimal,
  e.g. 77.16 -> 77.1 and 99.99 -> 99.9 (`truncate1`);
* displayed per-task rates are truncated to one decimal the same way.

`write_tables(results, out, method, size)` writes results.json, results.csv, results.md and one
bar chart per level (`<level>.png`) with the paper's numbers of (method, size) beside ours.
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

from eval import paper


def truncate1(x: float) -> float:
  """Truncate to one decimal (toward zero); tolerant of float representation (77.1 stays 77.1)."""
  y = math.floor(abs(float(x)) * 10.0 + 1e-6) / 10.0
  return math.copysign(y, x) if x else 0.0


def rate(cell: dict) -> float:
  """Success rate in % of one task cell {"success", "episodes"}."""
  n = int(cell["episodes"])
  if n <= 0:
    raise ValueError(f"a task cell needs episodes > 0, got {cell}")
  return 100.0 * int(cell["success"]) / n


def level_mean(rates) -> float:
  """The paper's aggregation: the mean of the task rates truncated to one decimal."""
  rates = list(rates)
  if not rates:
    raise ValueError("level_mean of no tasks")
  return truncate1(sum(rates) / len(rates))


def _paper_or_none(level, task, method, size):
  if method not in paper.METHODS or size not in paper.SIZES or level not in paper.LEVELS:
    return None
  return paper.per_task(level, method, size).get(task)


def rows(results: dict, method: str = "vima", size: str = "200M") -> list[dict]:
  """Flat rows (one per level x task, plus one "mean" row per level) with the paper beside."""
  out = []
  for level, tasks in results.items():
    rs = []
    for task, cell in tasks.items():
      r = rate(cell)
      rs.append(r)
      out.append(dict(level=level, task=task, success=int(cell["success"]),
                      episodes=int(cell["episodes"]), rate=truncate1(r),
                      mean_steps=cell.get("mean_steps"),
                      paper=_paper_or_none(level, task, method, size)))
    pm = paper.level_mean(level, method, size) if (
        level in paper.LEVELS and method in paper.METHODS and size in paper.SIZES) else None
    out.append(dict(level=level, task="mean", success=None, episodes=sum(
        int(c["episodes"]) for c in tasks.values()), rate=level_mean(rs), mean_steps=None,
        paper=pm))
  return out


def _fmt(x):
  return "–" if x is None else f"{x:.1f}"


def markdown(results: dict, method: str = "vima", size: str = "200M", title: str = "") -> str:
  """One Markdown table per level: task | ours | paper (method, size) | episodes."""
  label = f"paper {paper.METHOD_LABELS.get(method, method)} {size}"
  lines = [f"## {title}", ""] if title else []
  by_level: dict[str, list] = {}
  for r in rows(results, method, size):
    by_level.setdefault(r["level"], []).append(r)
  for level, rs in by_level.items():
    lines += [f"### {level}", "", f"| task | ours | {label} | episodes | mean steps |",
              "|---|---|---|---|---|"]
    for r in rs:
      name = "**mean**" if r["task"] == "mean" else r["task"]
      steps = "" if r["mean_steps"] is None else f"{r['mean_steps']:.2f}"
      lines.append(f"| {name} | {_fmt(r['rate'])} | {_fmt(r['paper'])} | {r['episodes']} | "
                   f"{steps} |")
    lines.append("")
  return "\n".join(lines)


def bar_chart(level: str, rs: list[dict], path: Path, method: str, size: str) -> None:
  """Grouped bars (ours vs paper) per task of one level, PNG."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  names = [r["task"] for r in rs]
  ours = [r["rate"] for r in rs]
  theirs = [r["paper"] if r["paper"] is not None else float("nan") for r in rs]
  x = range(len(names))
  fig, ax = plt.subplots(figsize=(max(6.0, 0.7 * len(names) + 2), 4.0))
  ax.bar([i - 0.2 for i in x], ours, 0.4, label="ours")
  ax.bar([i + 0.2 for i in x], theirs, 0.4,
         label=f"paper {paper.METHOD_LABELS.get(method, method)} {size}")
  ax.set_xticks(list(x))
  ax.set_xticklabels(names, rotation=45, ha="right", fontsize=8)
  ax.set_ylim(0, 105)
  ax.set_ylabel("success (%)")
  ax.set_title(f"{level}")
  ax.legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=100)
  plt.close(fig)


def write_tables(results: dict, out: str | Path, method: str = "vima", size: str = "200M",
                 meta: dict | None = None) -> dict[str, Path]:
  """Writes results.json / .csv / .md and <level>.png under `out`; -> {name: path}."""
  out = Path(out)
  out.mkdir(parents=True, exist_ok=True)
  rs = rows(results, method, size)
  paths = {"json": out / "results.json", "csv": out / "results.csv", "md": out / "results.md"}
  paths["json"].write_text(json.dumps(dict(meta=meta or {}, paper_method=method, paper_size=size,
                                           levels=results, rows=rs), indent=2))
  with paths["csv"].open("w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=list(rs[0]))
    w.writeheader()
    w.writerows(rs)
  paths["md"].write_text(markdown(results, method, size, (meta or {}).get("title", "")))
  for level in results:
    p = out / f"{level}.png"
    bar_chart(level, [r for r in rs if r["level"] == level and r["task"] != "mean"], p, method,
              size)
    paths[level] = p
  return paths
