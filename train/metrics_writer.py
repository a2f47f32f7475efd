"""Training logs: CSV rows, TensorBoard events (tensorboardX) and a PNG of the curves.

  w = MetricsWriter(workdir)           # <workdir>/train.csv, eval.csv, tb/, curves.png
  w.write("train", step, {"loss": ..., "acc/mean": ...})
  w.plot(); w.close()

Only process 0 writes (others get a no-op writer). A resumed run appends; `plot` keeps the last
row per step, so rows repeated after an interruption do not double up.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np


class MetricsWriter:
  def __init__(self, workdir: str | Path, enabled: bool = True):
    self.root, self.enabled = Path(workdir), enabled
    self._tb = None
    self._columns: dict[str, list[str]] = {}
    if enabled:
      self.root.mkdir(parents=True, exist_ok=True)
      from tensorboardX import SummaryWriter
      self._tb = SummaryWriter(str(self.root / "tb"))

  def write(self, split: str, step: int, metrics: dict) -> None:
    """One row of scalars for `split` ("train" or "eval") at `step`."""
    if not self.enabled:
      return
    row = {k: float(v) for k, v in metrics.items()}
    path = self.root / f"{split}.csv"
    if split not in self._columns:
      if path.exists() and path.stat().st_size:
        with path.open() as f:
          self._columns[split] = next(csv.reader(f))[1:]
      else:
        self._columns[split] = sorted(row)
        with path.open("w", newline="") as f:
          csv.writer(f).writerow(["step"] + self._columns[split])
    cols = self._columns[split]
    with path.open("a", newline="") as f:
      csv.writer(f).writerow([step] + [row.get(c, math.nan) for c in cols])
    for k, v in row.items():
      self._tb.add_scalar(f"{split}/{k}", v, step)
    self._tb.flush()

  def read(self, split: str) -> dict[str, np.ndarray]:
    """Columns of a CSV (last row per step wins), sorted by step."""
    path = self.root / f"{split}.csv"
    if not path.exists():
      return {}
    with path.open() as f:
      rows = list(csv.reader(f))
    if len(rows) < 2:
      return {}
    head, by_step = rows[0], {}
    for r in rows[1:]:
      by_step[int(float(r[0]))] = [float(x) if x not in ("", "nan") else math.nan for x in r]
    data = np.array([by_step[s] for s in sorted(by_step)], np.float64)
    return {h: data[:, i] for i, h in enumerate(head)}

  def plot(self, name: str = "curves.png") -> Path | None:
    """Loss (total and per head group) and accuracy curves -> <workdir>/<name>."""
    if not self.enabled:
      return None
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    tr, ev = self.read("train"), self.read("eval")
    if not tr:
      return None
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    ax[0].plot(tr["step"], tr["loss"], label="train loss", color="k", lw=2)
    for key in ("pose0_position", "pose0_rotation", "pose1_position", "pose1_rotation"):
      cols = [c for c in tr if c.startswith(f"ce/{key}")]
      if cols:
        ax[0].plot(tr["step"], np.mean([tr[c] for c in cols], 0), label=f"CE {key} (mean)", lw=1)
    if ev and "loss" in ev:
      ax[0].plot(ev["step"], ev["loss"], "o-", label="val loss", color="r")
    ax[0].set_xlabel("step"), ax[0].set_ylabel("cross-entropy"), ax[0].set_yscale("log")
    ax[0].legend(fontsize=7), ax[0].set_title("loss")
    ax[1].plot(tr["step"], tr["acc/mean"], label="train bin accuracy")
    if ev and "acc/mean" in ev:
      ax[1].plot(ev["step"], ev["acc/mean"], "o-", label="val bin accuracy", color="r")
    ax[1].set_xlabel("step"), ax[1].set_ylim(0, 1), ax[1].legend(), ax[1].set_title("accuracy")
    fig.tight_layout()
    out = self.root / name
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out

  def close(self) -> None:
    if self._tb is not None:
      self._tb.close()
