"""Appends benchmark rows to benchmarks/results.csv (one row per measured figure).

Every benchmark script calls `append(...)`; BENCHMARKS.md summarises the file. Rows record the
device, the backend, the configuration and the versions, so numbers from different machines are
never mixed up.
"""
from __future__ import annotations

import csv
import datetime
import json
import os
import platform

RESULTS = os.path.join(os.path.dirname(__file__), "results.csv")
COLUMNS = ("time", "benchmark", "metric", "value", "unit", "device", "backend", "num_envs",
           "config", "versions")


def device_name() -> str:
  """The accelerator's name (e.g. 'NVIDIA H100 80GB HBM3'), or the CPU's."""
  import jax
  dev = jax.devices()[0]
  if dev.platform == "cpu":
    return f"cpu ({os.cpu_count()} cores, {platform.processor() or platform.machine()})"
  return getattr(dev, "device_kind", str(dev))


def versions() -> str:
  out = {}
  for name in ("jax", "mujoco", "flax"):
    try:
      out[name] = __import__(name).__version__
    except ImportError:
      pass
  try:
    import warp
    out["warp"] = warp.__version__
  except ImportError:
    pass
  return json.dumps(out, sort_keys=True)


def append(benchmark: str, metric: str, value: float, unit: str, *, backend: str = "",
           num_envs: int | str = "", config: dict | None = None, path: str = RESULTS) -> dict:
  """Appends one row and returns it."""
  row = dict(
      time=datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
      benchmark=benchmark, metric=metric, value=f"{value:.6g}", unit=unit, device=device_name(),
      backend=backend, num_envs=num_envs, config=json.dumps(config or {}, sort_keys=True),
      versions=versions())
  new = not os.path.exists(path)
  with open(path, "a", newline="") as f:
    w = csv.DictWriter(f, fieldnames=COLUMNS)
    if new:
      w.writeheader()
    w.writerow(row)
  print(f"[{benchmark}] {metric} = {row['value']} {unit} ({row['device']}, {backend}, n={num_envs})")
  return row
