"""Small-file report of a real run (scripts/real_run.sh): curves, phase wall times, device.

  python -m train.report --workdir RUN --data DATA --phases PHASES.tsv --out OUT [--eval-dir DIR]

Idempotent: each call rebuilds, from whatever exists so far, the files that come back from the
GPU host (all small):
  OUT/real_run.json   device, phases (name, seconds, exit status), dataset (source, episodes,
                      complete), training summary (steps, wall, best/final val accuracy, timing),
                      evaluation means, and the validation curve's points
  OUT/val_curve.csv   step, val acc/mean, val loss, train acc/mean and train loss at that step
  OUT/val_curve.png   validation (and train) action-bin accuracy against step
The phases file has one tab-separated line per finished phase: name, seconds, exit status.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import platform
from pathlib import Path

import numpy as np

from train.metrics_writer import MetricsWriter


def read_phases(path) -> list[dict]:
  out = []
  if path and Path(path).is_file():
    for line in Path(path).read_text().splitlines():
      parts = line.split("\t")
      if len(parts) >= 3:
        out.append({"phase": parts[0], "seconds": float(parts[1]), "status": int(parts[2])})
  return out


def device_info() -> dict:
  """The accelerator as jax sees it (no computation is run)."""
  info = {"host": platform.node(), "python": platform.python_version()}
  try:
    import jax
    d = jax.devices()[0]
    info |= {"platform": d.platform, "device_kind": getattr(d, "device_kind", str(d)),
             "device_count": jax.device_count(), "jax": jax.__version__}
  except Exception as e:  # noqa: BLE001 -- the report must still be written
    info["error"] = f"{type(e).__name__}: {e}"
  return info


def dataset_info(root) -> dict:
  root = Path(root) if root else None
  if root is None or not (root / "manifest.json").is_file():
    return {"path": str(root), "exists": False}
  man = json.loads((root / "manifest.json").read_text())
  info = {"path": str(root), "exists": True, "complete": man.get("complete"),
          "source": man.get("identity", {}).get("source"),
          "tasks": len(man.get("identity", {}).get("tasks", [])),
          "episodes_per_task": man.get("identity", {}).get("episodes_per_task"),
          "episodes": sum(s.get("num_episodes", 0) for s in man.get("shards", [])),
          "shards": len(man.get("shards", []))}
  if (root / "summary.json").is_file():
    summ = json.loads((root / "summary.json").read_text())
    info["summary"] = {k: summ[k] for k in ("this_run", "failed_attempts", "wall_s", "profile")
                       if k in summ}
  return info


def val_curve(workdir) -> list[dict]:
  """[{step, val_acc, val_loss, train_acc, train_loss}] from <workdir>/eval.csv and train.csv."""
  w = MetricsWriter(workdir, enabled=False)
  ev, tr = w.read("eval"), w.read("train")
  rows = []
  for i, s in enumerate(ev.get("step", [])):
    row = {"step": int(s), "val_acc": float(ev["acc/mean"][i]), "val_loss": float(ev["loss"][i])}
    if tr:
      j = int(np.argmin(np.abs(tr["step"] - s)))
      row |= {"train_acc": float(tr["acc/mean"][j]), "train_loss": float(tr["loss"][j])}
    rows.append(row)
  return rows


def write_curve(rows: list[dict], out: Path) -> list[Path]:
  cols = ["step", "val_acc", "val_loss", "train_acc", "train_loss"]
  with (out / "val_curve.csv").open("w", newline="") as f:
    wr = csv.writer(f)
    wr.writerow(cols)
    for r in rows:
      wr.writerow([r.get(c, math.nan) for c in cols])
  files = [out / "val_curve.csv"]
  if rows:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    steps = [r["step"] for r in rows]
    ax.plot(steps, [r["val_acc"] for r in rows], "o-", color="r", label="validation")
    if "train_acc" in rows[0]:
      ax.plot(steps, [r["train_acc"] for r in rows], "--", color="k", label="train (logged)")
    ax.set_xlabel("optimiser step"), ax.set_ylabel("action-bin accuracy"), ax.set_ylim(0, 1)
    ax.set_title("VIMA behaviour cloning: action-bin accuracy"), ax.legend()
    fig.tight_layout()
    fig.savefig(out / "val_curve.png", dpi=100)
    plt.close(fig)
    files.append(out / "val_curve.png")
  return files


def build(workdir, data, phases, out, eval_dir=None, extra: dict | None = None) -> dict:
  out = Path(out)
  out.mkdir(parents=True, exist_ok=True)
  report = {"device": device_info(), "phases": read_phases(phases), "dataset": dataset_info(data)}
  wd = Path(workdir) if workdir else None
  if wd is not None and (wd / "summary.json").is_file():
    summ = json.loads((wd / "summary.json").read_text())
    report["train"] = {k: summ.get(k) for k in ("step", "wall_s", "best_val_acc", "final_eval",
                                               "timing", "trainable_params", "frozen_params",
                                               "device", "devices")}
  if wd is not None and (wd / "config.json").is_file():
    cfg = json.loads((wd / "config.json").read_text())
    report["train_config"] = {k: cfg.get(k) for k in ("name", "batch_size", "lr", "warmup_steps",
                                                      "cosine_steps", "num_train_steps",
                                                      "max_train_seconds", "t_buckets")}
    report["train_config"]["lm"] = cfg.get("lm")
  rows = val_curve(wd) if wd is not None and wd.is_dir() else []
  report["val_curve"] = rows
  write_curve(rows, out)
  ed = Path(eval_dir) if eval_dir else None
  if ed is not None and (ed / "results.json").is_file():  # eval.tables.write_tables
    try:
      res = json.loads((ed / "results.json").read_text())
    except ValueError:
      res = {}
    rows_ = res.get("rows", [])
    report["eval"] = {"means": {r["level"]: r["rate"] for r in rows_ if r.get("task") == "mean"},
                      "tasks": [r for r in rows_ if r.get("task") != "mean"],
                      "meta": {k: v for k, v in res.get("meta", {}).items() if k != "levels"}}
  report |= extra or {}
  (out / "real_run.json").write_text(json.dumps(report, indent=2, default=str))
  return report


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(prog="python -m train.report", description=__doc__.split("\n")[0])
  ap.add_argument("--workdir", default="")
  ap.add_argument("--data", default="")
  ap.add_argument("--phases", default="")
  ap.add_argument("--eval-dir", default="")
  ap.add_argument("--out", required=True)
  a = ap.parse_args(argv)
  r = build(a.workdir, a.data, a.phases, a.out, a.eval_dir)
  last = r["val_curve"][-1] if r["val_curve"] else None
  print(f"train.report: {len(r['phases'])} phases, dataset {r['dataset'].get('episodes')} episodes, "
        f"val points {len(r['val_curve'])}" + (f", last val acc {last['val_acc']:.4f} at step "
                                                f"{last['step']}" if last else ""))
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
