"""Device-kernel time of a few profiled steps, from jax.profiler's Perfetto trace (no TensorBoard).

    trace = profile_steps(lambda: compiled(*args), steps=2, log_dir="runs/prof/200M-threefry")
    print(format_summary(kernel_times(trace), steps=2))

`kernel_times` sums the complete ("X") events of the device streams: threads named "Stream ..."
of processes named "/device:..." (the GPU lines of jax's trace; XLA's derived "XLA Ops" /
"XLA Modules" lines are left out so nothing counts twice). Kernel names are grouped with digits
collapsed (`loop_multiply_fusion_12` -> `loop_multiply_fusion_N`), and split into GEMM kernels
(cuBLAS / CUTLASS / Triton gemm names) and the rest: the share of device time that is not
matmul is the first thing an MFU gap asks about. On a CPU-only host there are no device streams
and the summary says so.
"""
from __future__ import annotations

import collections
import glob
import gzip
import json
import os
import re

import jax

DERIVED = re.compile(r"XLA (Ops|Modules)|Steps|Framework|TensorFlow|Source|Launch|TraceMe", re.I)
GEMM = re.compile(r"gemm|xmma|cutlass|cublas|nvjet|matmul|dot_fusion|_dot_", re.I)


def profile_steps(fn, steps: int, log_dir: str) -> str | None:
  """Runs fn() `steps` times under jax.profiler.trace -> the Perfetto trace path (None if the
  profiler wrote none). fn returns what to block on."""
  os.makedirs(log_dir, exist_ok=True)
  with jax.profiler.trace(log_dir, create_perfetto_trace=True):
    for _ in range(steps):
      jax.block_until_ready(fn())
  found = glob.glob(os.path.join(log_dir, "**", "perfetto_trace.json.gz"), recursive=True)
  return max(found, key=os.path.getmtime) if found else None


def kernel_times(trace_path: str) -> dict:
  """{"kernels": {grouped name: [total us, count]}, "busy_us": total, "gemm_us": gemm total,
  "streams": number of device streams summed, "lines": {device line: total us} (all of them,
  derived ones included, to check what was summed)}."""
  with gzip.open(trace_path, "rt") as f:
    data = json.load(f)
  events = data["traceEvents"] if isinstance(data, dict) else data
  procs, threads = {}, {}
  for e in events:
    if e.get("ph") == "M" and e.get("name") == "process_name":
      procs[e["pid"]] = e["args"]["name"]
    elif e.get("ph") == "M" and e.get("name") == "thread_name":
      threads[(e["pid"], e.get("tid"))] = e["args"]["name"]
  device = {k for k in threads if procs.get(k[0], "").startswith("/device:")}
  streams = {k for k in device if threads[k].startswith("Stream")}
  if not streams:  # another naming: every device line but XLA's derived ones
    streams = {k for k in device if not DERIVED.search(threads[k])}
  kernels = collections.defaultdict(lambda: [0.0, 0])
  lines = collections.Counter()
  for e in events:
    key = (e.get("pid"), e.get("tid"))
    if e.get("ph") == "X" and key in device:
      lines[f"{procs[key[0]]} {threads[key]}"] += float(e.get("dur", 0.0))
    if e.get("ph") == "X" and key in streams:
      k = kernels[re.sub(r"\d+", "N", e.get("name", "?"))[:120]]
      k[0] += float(e.get("dur", 0.0))
      k[1] += 1
  busy = sum(v[0] for v in kernels.values())
  gemm = sum(v[0] for n, v in kernels.items() if GEMM.search(n))
  return {"kernels": dict(kernels), "busy_us": busy, "gemm_us": gemm, "streams": len(streams),
          "lines": dict(lines)}


def format_summary(t: dict, steps: int, top: int = 25) -> str:
  """Per-step device busy time, its GEMM share, and the `top` kernel groups by time."""
  if not t["streams"]:
    return "  profile: no device streams in the trace (CPU host?)"
  per = lambda us: us / steps / 1e3
  lines = [f"  profile: device busy {per(t['busy_us']):.1f} ms/step over {t['streams']} "
           f"stream(s); GEMM kernels {per(t['gemm_us']):.1f} ms "
           f"({100 * t['gemm_us'] / max(t['busy_us'], 1e-9):.0f}%), other "
           f"{per(t['busy_us'] - t['gemm_us']):.1f} ms"]
  for name, us in sorted(t.get("lines", {}).items(), key=lambda kv: -kv[1])[:8]:
    lines.append(f"  line {per(us):8.1f} ms/step  {name}")
  ranked = sorted(t["kernels"].items(), key=lambda kv: -kv[1][0])[:top]
  for name, (us, n) in ranked:
    lines.append(f"  {per(us):8.2f} ms/step {100 * us / t['busy_us']:5.1f}% x{n // steps:<5d} "
                 f"{'GEMM ' if GEMM.search(name) else ''}{name}")
  return "\n".join(lines)
