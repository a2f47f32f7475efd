"""Forward+backward throughput and MFU of the policies (bf16 compute, fp32 params).

    python -m benchmarks.model --model vima --sizes 20M,92M,200M --batch 128     # GPU run
    python -m benchmarks.model --sizes 2M --batch 2 --lm tiny --quick --iters 2  # CPU check

The batch is realistic for VIMA-Bench: a prompt of `--prompt-words` words plus `--prompt-images`
single-object images (2 slots per view, so 4 tokens each; 32 + 2 * 4 = 40 raw prompt tokens by
default) and `--steps` steps with `--objects` slots per view (Q = 2 * objects tokens per step).
FLOPs per step come from XLA's cost analysis of the compiled gradient function; MFU = FLOPs /
step time / peak dense bf16 FLOP/s of the device (H100/H200 SXM: 989 TFLOP/s). One row per
figure goes to benchmarks/results.csv (`benchmarks.results.append`).
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn

from benchmarks.results import append, device_name
from models import baselines, sizes
from models.vima import Batch, Images, Prompt, loss_fn, make_prompt_layout

PEAK_BF16 = {"H100": 989e12, "H200": 989e12, "A100": 312e12}
QUICK = dict(vit_width=32, vit_layers=1, vit_heads=2, vit_output_dim=32, bbox_hidden=16,
             action_hidden=16, head_hidden=16, embed_dim=64, n_layers=1, xattn_heads=2,
             sattn_heads=2)


class TinyLM(nn.Module):
  """Random stand-in language model (width 64) for CPU checks without the MiniLM weights."""

  @property
  def width(self):
    return 64

  def setup(self):
    self.emb = nn.Embed(1000, 64)
    self.attn = nn.MultiHeadDotProductAttention(2)

  def embed(self, ids):
    return self.emb(ids)

  def encode(self, x, mask, deterministic=True):
    return x + self.attn(x, x, mask=mask[:, None, None, :])


def peak_flops() -> float:
  name = device_name()
  for key, value in PEAK_BF16.items():
    if key in name:
      return value
  return float("nan")


def make_batch(b, steps, objects, words, images, frame_hw, seed=0):
  rng = np.random.default_rng(seed)
  items = [int(w) for w in rng.integers(1, 999, words)]
  for p in range(images):  # images spread through the text
    items.insert((p + 1) * words // (images + 1) + p, ("image", p))
  rows = make_prompt_layout(items, len(items))
  tile = lambda r: jnp.asarray(np.tile(r[None], (b, 1)))

  def imgs(lead, n):
    mask = np.ones((*lead, 2, n), bool)
    mask[..., n // 2:] = False  # a half-full scene
    return Images(jnp.asarray(rng.integers(0, 256, (*lead, 2, n, 3, 32, 32)), jnp.uint8),
                  jnp.asarray(rng.integers(0, 128, (*lead, 2, n, 4)), jnp.int32),
                  jnp.asarray(mask),
                  jnp.asarray(rng.integers(0, 256, (*lead, 2, 3, *frame_hw)), jnp.uint8))

  prompt = Prompt(tile(rows[0]), tile(rows[1]), tile(rows[2]), imgs((b, images), 2))
  return Batch(prompt, imgs((b, steps), objects), jnp.zeros((b, steps), jnp.int32),
               jnp.asarray(rng.integers(0, 50, (b, steps, 12)), jnp.int32),
               jnp.ones((b, steps), bool))


def bench(model_name, size, args, lm, lm_params):
  overrides = dict(dtype="bfloat16", max_prompt_len=args.prompt_words + 4 * args.prompt_images)
  if args.quick:
    overrides.update(QUICK)
  cfg = sizes.get_config(model_name, size, **overrides)
  model = baselines.make_model(cfg, lm)
  batch = make_batch(args.batch, args.steps, args.objects, args.prompt_words, args.prompt_images,
                     cfg.frame_hw)
  params = jax.jit(model.init)(jax.random.key(0), batch)
  if lm_params is not None:
    params = {"params": dict(params["params"], lm=lm_params)}

  def loss(p, batch, key):
    return loss_fn(model.apply(p, batch, False, rngs={"dropout": key}), batch)[0]

  grad = jax.jit(jax.value_and_grad(loss))
  key = jax.random.key(1)
  t0 = time.perf_counter()
  compiled = grad.lower(params, batch, key).compile()
  compile_s = time.perf_counter() - t0
  cost = compiled.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
  for _ in range(args.warmup):
    jax.block_until_ready(compiled(params, batch, key))
  t0 = time.perf_counter()
  for _ in range(args.iters):
    out = compiled(params, batch, key)
  jax.block_until_ready(out)
  step_s = (time.perf_counter() - t0) / args.iters
  n_params = sum(x.size for x in jax.tree.leaves(params["params"]))
  conf = dict(model=model_name, size=size, batch=args.batch, steps=args.steps,
              objects_per_view=args.objects, prompt_tokens=cfg.max_prompt_len, dtype=cfg.dtype,
              lm=args.lm, quick=args.quick, params=int(n_params), flops_per_step=flops)
  name = "model_fwd_bwd"
  append(name, "samples_per_s", args.batch / step_s, "samples/s", backend=jax.default_backend(),
         num_envs=args.batch, config=conf)
  append(name, "step_time", step_s * 1e3, "ms", backend=jax.default_backend(),
         num_envs=args.batch, config=conf)
  append(name, "compile_time", compile_s, "s", backend=jax.default_backend(),
         num_envs=args.batch, config=conf)
  append(name, "mfu", flops / step_s / peak_flops(), "fraction", backend=jax.default_backend(),
         num_envs=args.batch, config=conf)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--model", default="vima", choices=list(baselines.MODELS))
  ap.add_argument("--sizes", default="20M,92M,200M")
  ap.add_argument("--batch", type=int, default=128)
  ap.add_argument("--steps", type=int, default=6)
  ap.add_argument("--objects", type=int, default=4, help="object slots per view")
  ap.add_argument("--prompt-words", type=int, default=32)
  ap.add_argument("--prompt-images", type=int, default=2)
  ap.add_argument("--lm", default="minilm", choices=["minilm", "t5", "tiny"])
  ap.add_argument("--lm-path", default=None)
  ap.add_argument("--quick", action="store_true", help="tiny widths (CPU smoke check)")
  ap.add_argument("--warmup", type=int, default=2)
  ap.add_argument("--iters", type=int, default=10)
  args = ap.parse_args(argv)
  if args.lm == "tiny":
    lm, lm_params = TinyLM(), None
  else:
    from models.language import load_language_model
    lm, lm_params, _ = load_language_model(args.lm, args.lm_path)
  for size in args.sizes.split(","):
    bench(args.model, size, args, lm, lm_params)


if __name__ == "__main__":
  main()
