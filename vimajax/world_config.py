"""The configuration of `vimajax.world.World` (`vimajax.world` re-exports all of this): its
implementations, `WorldConfig`, the Warp graph modes and `WorldError`."""
from __future__ import annotations

import dataclasses
import os

from vimajax import layout as L

IMPLS = ("jax", "warp")


class WorldError(ValueError):
  """Unsupported world configuration."""


@dataclasses.dataclass(frozen=True)
class WorldConfig:
  impl: str = "jax"  # "jax" (CPU/CI) or "warp" (NVIDIA GPU)
  num_slots: int = L.MAX_OBJECTS
  with_arm: bool = True
  max_contact_points: int = 64  # MJX-JAX: contacts kept per condim group (most penetrating)
  max_geom_pairs: int = 48  # MJX-JAX: pairs kept per collider group (nearest by bound sphere)
  touch_dist: float = 0.0  # a contact with dist < touch_dist counts as touching
  num_envs: int = 1  # warp only: worlds per batch (render context and contact buffers)
  naconmax_per_env: int = 160  # warp only: contact buffer = this x num_envs
  njmax_per_env: int = 768  # warp only: constraint rows per world
  # warp only: who captures CUDA graphs of the Warp kernels (GRAPH_MODES). "auto": the environment
  # variable VIMAJAX_GRAPH_MODE if set, else MJX's default (Warp on a GPU: one graph per distinct
  # set of buffer addresses; JAX on the CPU). "none" launches the kernels one by one; "jax" lets
  # XLA capture them in its own command buffers; "warp_staged" / "warp_staged_ex" capture one
  # Warp graph over staging buffers, with the copies in / out inside it or outside it (no new
  # capture when XLA hands the call other buffer addresses).
  graph_mode: str = "auto"


GRAPH_MODES = ("auto", "warp", "jax", "none", "warp_staged", "warp_staged_ex")
CPU_GRAPH_MODES = ("auto", "jax", "none")  # Warp captures no graph of a CPU FFI call


def graph_mode_name(name: str) -> str:
  """WorldConfig.graph_mode with "auto" resolved through VIMAJAX_GRAPH_MODE (still "auto" when
  that is unset: MJX's default, which captures CUDA graphs on a GPU)."""
  if name == "auto":
    name = os.environ.get("VIMAJAX_GRAPH_MODE", "auto")
    if name not in GRAPH_MODES:
      raise WorldError(f"unknown VIMAJAX_GRAPH_MODE {name!r}; valid: {', '.join(GRAPH_MODES)}")
  return name


def _graph_mode(name: str, platform: str = "gpu"):
  """WorldConfig.graph_mode (checked by World) -> mjx's GraphMode (None: MJX's default). On a CPU
  `platform` only the modes Warp's CPU FFI calls take are valid (auto, jax, none)."""
  name = graph_mode_name(name)
  if platform == "cpu" and name not in CPU_GRAPH_MODES:
    raise WorldError(f"graph_mode {name!r} captures CUDA graphs, which need a GPU; valid on the "
                     f"CPU: {', '.join(CPU_GRAPH_MODES)}")
  if name == "auto":
    return None
  import warp as wp
  return getattr(wp.JaxCallableGraphMode, name.upper())
