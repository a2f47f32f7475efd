"""The arguments of the simulator source (`vimajax.sim_source.SimSource`) and their checks.

`backend` (auto | jax | warp) -> the world impl (`resolve_impl`), the default executor (kinematic |
physics) of a backend and the default queue (episodes per env slot per call) of an executor.
Bad values raise `SimSourceError`. Moved out of `vimajax.sim_source`, which re-exports them.
"""
from __future__ import annotations

import jax

EXECUTORS = ("kinematic", "physics")
BACKENDS = ("auto", "jax", "warp")
MAX_CALL_EPISODES = 16384  # cap of the default queue: one call's frames stay in host memory


class SimSourceError(ValueError):
  """Bad simulator-source arguments."""


def resolve_impl(backend: str) -> str:
  """World impl of a backend name: "warp" | "jax" ("auto": warp on a GPU)."""
  if backend not in BACKENDS:
    raise SimSourceError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
  if backend == "auto":
    return "warp" if jax.default_backend() == "gpu" else "jax"
  return backend


def default_executor(backend: str) -> str:
  """'physics' on the warp backend or a GPU, else 'kinematic'."""
  return "physics" if resolve_impl(backend) == "warp" or jax.default_backend() == "gpu" else "kinematic"


def default_queue(executor: str, num_envs: int) -> int:
  """Episodes per env slot per call: the physics executor queues (episode-level continuous
  batching, `vimajax.rollout_queue`) up to 4 per slot and at most 16384 per call (host memory of
  the rendered frames); the kinematic executor runs lockstep (1)."""
  from vimajax.rollout_queue import DEFAULT_QUEUE
  return max(1, min(DEFAULT_QUEUE, MAX_CALL_EPISODES // num_envs)) if executor == "physics" else 1
