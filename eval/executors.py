"""The protocol's executors: "kinematic", or MJX physics on a World sized for the batch."""
from __future__ import annotations

import jax

from vimajax import rollout as ro

EXECUTORS = ("kinematic", "physics")


def make_executor(name: str, num_envs: int, backend: str = "auto"):
  """"kinematic", or a PhysicsExecutor on a world for `num_envs` worlds (backend auto: MJX-Warp
  on a GPU, else MJX-JAX; warp sizes its shared contact buffer for the batch)."""
  if name not in EXECUTORS:
    raise ValueError(f"unknown executor {name!r}; valid: {', '.join(EXECUTORS)}")
  if name == "kinematic":
    return "kinematic"
  from vimajax.sim_source import resolve_impl
  from vimajax.world import World, WorldConfig
  impl = resolve_impl(backend)
  return ro.PhysicsExecutor(World(WorldConfig(impl=impl, num_envs=num_envs if impl == "warp" else 1)))


def captures_graphs(executor) -> bool:
  """Whether rollouts on `executor` may capture CUDA graphs (MJX-Warp physics on a GPU, unless
  the World's graph mode, or VIMAJAX_GRAPH_MODE for "auto", is "none")."""
  from vimajax.world_config import graph_mode_name
  world = getattr(executor, "world", None)
  return (world is not None and world.config.impl == "warp" and jax.default_backend() == "gpu"
          and graph_mode_name(world.config.graph_mode) != "none")
