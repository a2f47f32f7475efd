"""The optimiser of spec §9.2: AdamW, linear warm-up then cosine, global-norm clipping, and the
language model's frozen layers / layer-wise lr decay (§4.2) through `optax.multi_transform`.

Labels over the policy's param tree (`{"lm": ..., "obj_encoder": ..., ...}`):
* every parameter outside `lm`            -> "policy"        AdamW(schedule)
* `lm` layer i among the last n_trainable -> "lm_layer_{i}"  AdamW(decay**(L - i) * schedule)
* the rest of `lm` (embeddings, earlier layers, word table) -> "frozen" (no update, no state)

Frozen gradients are zeroed before clipping, so the clip norm counts trainable parameters only.
"""
from __future__ import annotations

import functools

import jax
import numpy as np
import optax

from models import language

POLICY = "policy"
LM_KEY = "lm"


def lr_schedule(config) -> optax.Schedule:
  """Linear warm-up 0 -> lr over warmup_steps, then cosine to end_lr_factor * lr over cosine_steps
  (constant afterwards). The paper gives 7K warm-up + 17K cosine; the total is read as 24K [U]."""
  if config.warmup_steps < 0 or config.cosine_steps < 1:
    raise ValueError(f"need warmup_steps >= 0 and cosine_steps >= 1, got {config.warmup_steps}, "
                     f"{config.cosine_steps}")
  return optax.warmup_cosine_decay_schedule(
      init_value=0.0, peak_value=config.lr, warmup_steps=config.warmup_steps,
      decay_steps=config.warmup_steps + config.cosine_steps,
      end_value=config.lr * config.end_lr_factor)


def param_labels(params: dict, config) -> dict:
  """Same-structure tree of optimiser labels (see module docstring)."""
  labels = {k: jax.tree.map(lambda _: POLICY, v) for k, v in params.items() if k != LM_KEY}
  if LM_KEY in params:
    labels[LM_KEY] = language.trainable_labels(params[LM_KEY], config.lm.n_trainable,
                                               config.lm.train_final_norm)
  return labels


def make_optimizer(params: dict, config) -> tuple[optax.GradientTransformation, optax.Schedule]:
  """-> (tx, schedule). tx = chain(zero frozen grads, clip_by_global_norm, multi_transform)."""
  schedule = lr_schedule(config)
  adamw = functools.partial(optax.adamw, b1=config.b1, b2=config.b2, eps=config.eps,
                            weight_decay=config.weight_decay)
  labels = param_labels(params, config)
  transforms = {POLICY: adamw(schedule)}
  if LM_KEY in params:
    n_layers = language.num_layers_of(params[LM_KEY])
    transforms.update(language.language_transforms(
        schedule, n_layers, adamw, config.lm.n_trainable, config.lm.layer_decay,
        config.lm.train_final_norm))
  else:
    transforms[language.FROZEN] = optax.set_to_zero()
  tx = optax.chain(grad_preprocess(labels, config.grad_clip),
                   optax.multi_transform(transforms, labels))
  return tx, schedule


def grad_preprocess(labels: dict, clip: float) -> optax.GradientTransformation:
  """Zeroes frozen gradients, then clips the global norm (of the trainable ones) to `clip`."""
  frozen = jax.tree.map(lambda lab: lab == language.FROZEN, labels)
  return optax.chain(optax.masked(optax.set_to_zero(), frozen),
                     optax.clip_by_global_norm(clip) if clip > 0 else optax.identity())


def trainable_count(params: dict, config) -> tuple[int, int]:
  """(trainable, frozen) parameter counts."""
  labels = param_labels(params, config)
  sizes = jax.tree.map(lambda p, lab: (int(np.prod(p.shape)), lab), params, labels,
                       is_leaf=lambda x: hasattr(x, "shape"))
  leaves = jax.tree.leaves(sizes, is_leaf=lambda x: isinstance(x, tuple))
  frozen = sum(n for n, lab in leaves if lab == language.FROZEN)
  return sum(n for n, _ in leaves) - frozen, frozen
