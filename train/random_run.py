"""A train.bc-style run directory holding a randomly initialised VIMA agent.

Used where the weights do not matter but the load path must be the real one: the evaluation
benchmark (protocol wall time does not depend on the weights) and the checkpoint round-trip test.
The directory has config.json (`base.make_config("vima", size)`), orbax checkpoints/latest at
`step` and random_init.json saying what it is.
"""
from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

# A model small enough for CPU smoke runs (tests and `benchmarks.eval --tiny`).
TINY_MODEL = dict(embed_dim=32, n_layers=1, xattn_heads=2, sattn_heads=2, vit_width=32,
                  vit_layers=1, vit_heads=2, vit_output_dim=32, bbox_hidden=32, action_hidden=32,
                  head_hidden=32, max_prompt_len=64, dtype="float32")


def example_batch(c):
  """A one-episode, one-step `models.Batch` of zeros shaped for config `c` (for init / shapes)."""
  import models
  from vimajax.policy import images_like
  n, L = c.prompt_slots, c.max_prompt_items
  z = lambda s, d=jnp.int32: jnp.zeros(s, d)
  return models.Batch(
      prompt=models.Prompt(z((1, L)), z((1, L)), z((1, L)), models.Images(
          z((1, 2, 2, n, 3, 32, 32), jnp.uint8), z((1, 2, 2, n, 4)), z((1, 2, 2, n), bool))),
      obs=jax.tree.map(lambda x: x[None, None], images_like(c.obs_slots, True, False)),
      ee=z((1, 1)), actions=z((1, 1, 12)), step_mask=jnp.ones((1, 1), bool))


def write_random_run(run_dir, size: str = "20M", tiny: bool = False, seed: int = 0,
                     step: int = 0, scale: float = 0.02):
  """Writes the run directory; params ~ N(0, scale^2) in the model's shapes, drawn from `seed`.
  `tiny` swaps in TINY_MODEL and a tiny LM, else the LM is random-init of MiniLM's architecture.
  -> (run_dir Path, params pytree)."""
  from train import checkpoints, train_lib
  from train.configs import base
  run = Path(run_dir)
  run.mkdir(parents=True, exist_ok=True)
  c = base.make_config("vima", size)
  if tiny:
    c.lm.tiny = True
    for k, v in TINY_MODEL.items():
      c.model[k] = v
  else:
    c.lm.random_init = True
  (run / "config.json").write_text(c.to_json(indent=2))
  _, model, _ = train_lib.build_model(c)
  shapes = jax.eval_shape(lambda: model.init({"params": jax.random.PRNGKey(0),
                                              "dropout": jax.random.PRNGKey(1)},
                                             example_batch(c))["params"])
  rng = np.random.default_rng(seed)
  params = jax.tree.map(lambda s: jnp.asarray(scale * rng.standard_normal(s.shape), s.dtype),
                        shapes)
  ck = checkpoints.Checkpointer(run, keep_best=False, use_async=False)
  ck.save_latest(step, {"step": jnp.asarray(step), "params": params})
  ck.wait()
  n_params = sum(int(np.prod(s.shape)) for s in jax.tree.leaves(shapes))
  (run / "random_init.json").write_text(json.dumps(dict(size=size, tiny=tiny, params=n_params)))
  return run, params
