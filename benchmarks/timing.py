"""Timing helper shared by the benchmarks: first call (compile) and steady state separately."""
from __future__ import annotations

import time

import jax


def timed(fn, *args, reps: int):
  """(output, first-call seconds, mean seconds per call over `reps` further calls)."""
  t = time.perf_counter()
  out = jax.block_until_ready(fn(*args))
  first = time.perf_counter() - t
  t = time.perf_counter()
  for _ in range(reps):
    out = jax.block_until_ready(fn(*args))
  return out, first, (time.perf_counter() - t) / max(reps, 1)
