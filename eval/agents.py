"""Learned agents in the evaluation protocol (`eval.protocol` re-exports this module's names): a
training run's checkpoint loaded as model, params and input spec (`load_checkpoint`), and the
observer and prompt builder the rollout feeds it with (`agent_io`)."""
from __future__ import annotations

import collections
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from eval import variants
from eval.levels import ProtocolError
from vimajax import policy as pol
from vimajax import rollout as ro


def load_checkpoint(run_dir) -> dict:
  """A training run directory (config.json + checkpoints/{best,latest}) -> model, params and the
  input spec it was trained with (obs/prompt slots, objects/frames, tokenizer)."""
  import ml_collections
  import orbax.checkpoint as ocp
  from train import input_pipeline, train_lib
  run = Path(run_dir)
  if not (run / "config.json").is_file():
    raise ProtocolError(f"{run} has no config.json (expected a train.bc workdir)")
  cfg = ml_collections.ConfigDict(json.loads((run / "config.json").read_text()))
  mc, model, _ = train_lib.build_model(cfg)
  params = None
  for sub in ("best", "latest"):
    mgr = ocp.CheckpointManager((run / "checkpoints" / sub).absolute())
    step = mgr.latest_step()
    if step is not None:
      state = mgr.restore(step, args=ocp.args.StandardRestore())
      params = state["params"] if isinstance(state, dict) else state.params
      break
  if params is None:
    raise ProtocolError(f"no checkpoint under {run / 'checkpoints'} (best or latest)")
  spec = input_pipeline.make_spec(cfg, mc)
  tok = input_pipeline.tokenizer_for(cfg.lm.name, cfg.lm.path)
  return dict(model=model, params=params, spec=spec, tokenizer=tok, method=mc.model, size=mc.size,
              lm_name=cfg.lm.name)


def agent_io(ag: dict, executor, num_envs: int, variant: str | None):
  """-> (observer for the rollout, prompt_builder(episodes, taskset, keys) -> PromptObs [B]);
  prompt_builder.clock: a Counter of its seconds by part (`build_prompts`; upload_s: to device)."""
  from vimajax.world import World, WorldConfig
  spec = ag["spec"]
  if isinstance(executor, ro.PhysicsExecutor):
    world = executor.world
  else:
    world = World(WorldConfig())
  if world.config.impl == "warp":  # GPU: observations and prompt images by the warp ray tracer
    from vimajax.data.schema import DataConfig
    from vimajax.render import WarpRenderer
    from vimajax.sim_render import WarpItems
    observer = pol.WarpObserver(WarpRenderer(world, num_envs), spec.obs_slots, spec.objects,
                                spec.frames)
    prompts_obs = pol.ItemsObserver(WarpItems(world, num_envs, DataConfig()), spec.objects,
                                    spec.frames)
  else:
    cpu = pol.CpuObserver(world, spec.obs_slots, spec.objects, spec.frames)
    observer = prompts_obs = cpu
  transform = variants.prompt_transform(variant, ag["lm_name"])

  clock = collections.Counter()

  def prompt_builder(episodes, ts, keys):
    p = pol.build_prompts(episodes, ts, ag["tokenizer"], prompts_obs,
                          max_items=spec.max_prompt_items, prompt_slots=spec.prompt_slots,
                          transform=transform, keys=keys, clock=clock)
    t = time.perf_counter()
    p = jax.tree.map(jnp.asarray, p)
    clock["upload_s"] += time.perf_counter() - t
    return p

  prompt_builder.clock = clock  # seconds by part, summed over calls (`build_prompts`)
  return observer, prompt_builder
