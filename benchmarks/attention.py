"""Controller attention alone: the explicit softmax `attend` against the Pallas flash kernels
(models.flash_attention) under several block / warp settings, forward+backward, at the VIMA-200M
shapes of benchmarks.model (batch 128, 8 steps x 19 = 152 history tokens, 256 prompt slots, 24
heads of 32).

    python -m benchmarks.attention                                   # GPU: both cases, all configs
    python -m benchmarks.attention --batch 2 --lq 40 --lk 24 --heads 2 --iters 1 \\
        --configs 16x16x4 --results /tmp/a.csv                       # CPU check (interpreted)

Cases: "self" (causal over the history, dropout --dropout on the weights, as SABlock) and "cross"
(history queries -> prompt keys, no dropout, as XAttention). Each implementation's step is
jax.grad of sum(attend(...) * g) wrt q, k, v in bf16, timed after a warm-up; the rows give ms per
step, the attention-product TFLOP/s (12 B h Lq Lk d per step, as benchmarks.model counts them) and,
for flash, the speed-up over softmax and the largest deviation from softmax's output and
gradients without dropout (same bf16 inputs, relative to softmax's largest value). Configs are
"<block_q>x<block_k>x<num_warps>"; the fastest flash config is printed last.
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import results
from models import controller
from models.flash_attention import flash_attend


class _Dropout:
  """The `dropout` argument of controller.attend: nn.Dropout's rule with an explicit key."""

  def __init__(self, rate: float, key):
    self.rate, self.key = rate, key

  def __call__(self, p, deterministic=True):
    if deterministic or self.rate == 0:
      return p
    keep = jax.random.bernoulli(self.key, 1.0 - self.rate, p.shape)
    return jnp.where(keep, p / (1.0 - self.rate), 0.0)


def parse_configs(text: str) -> list[tuple[int, int, int]]:
  """"64x64x4,128x64x8" -> [(64, 64, 4), (128, 64, 8)]; ValueError on a malformed entry."""
  out = []
  for item in (t.strip() for t in text.split(",") if t.strip()):
    try:
      bq, bk, warps = (int(x) for x in item.split("x"))
    except ValueError:
      raise ValueError(f"--configs entry {item!r}: expected <block_q>x<block_k>x<num_warps>, "
                       "e.g. 64x64x4") from None
    out.append((bq, bk, warps))
  if not out:
    raise ValueError("--configs: give at least one <block_q>x<block_k>x<num_warps>")
  return out


def inputs(batch, lq, lk, heads, dim, causal, seed=0):
  """(q, k, v, cotangent g, AttnMask) in bf16: random keys masked at 20%, slot 0 kept."""
  ks = jax.random.split(jax.random.key(seed), 5)
  q = jax.random.normal(ks[0], (batch, lq, heads, dim), jnp.bfloat16)
  k = jax.random.normal(ks[1], (batch, lk, heads, dim), jnp.bfloat16)
  v = jax.random.normal(ks[2], (batch, lk, heads, dim), jnp.bfloat16)
  g = jax.random.normal(ks[3], (batch, lq, heads * dim), jnp.bfloat16)
  key_mask = (jax.random.uniform(ks[4], (batch, lk)) > 0.2).at[:, 0].set(True)
  mask = controller.AttnMask(jnp.arange(lq), jnp.arange(lk), key_mask, causal)
  return q, k, v, g, mask


def step_fn(impl: str, mask, rate: float, cfg=None):
  """jit(grad) of sum(attention(q, k, v) * g) wrt (q, k, v) for impl "softmax" | "flash"."""
  def out(q, k, v, key):
    if impl == "softmax":
      return controller.attend(q, k, v, mask, _Dropout(rate, key), deterministic=rate == 0)
    bq, bk, warps = cfg
    return flash_attend(q, k, v, mask.q_idx, mask.k_idx, mask.key_mask, mask.causal,
                        dropout_rate=rate, rng=key, deterministic=rate == 0, block_q=bq,
                        block_k=bk, num_warps=warps)

  def loss(q, k, v, g, key):
    return jnp.sum(out(q, k, v, key).astype(jnp.float32) * g.astype(jnp.float32))

  return jax.jit(jax.grad(loss, argnums=(0, 1, 2))), jax.jit(out)


def time_step(fn, args, iters: int) -> float:
  jax.block_until_ready(fn(*args))  # compile + warm-up
  jax.block_until_ready(fn(*args))
  t0 = time.perf_counter()
  for _ in range(iters):
    r = fn(*args)
  jax.block_until_ready(r)
  return (time.perf_counter() - t0) / iters


def outputs_and_grads(fns, q, k, v, g):
  """(output, dq, dk, dv) without dropout, from step_fn's pair for rate 0."""
  key = jax.random.key(0)
  grad, out = fns
  return (out(q, k, v, key), *grad(q, k, v, g, key))


def deviation(ref, flash) -> float:
  """Largest |flash - softmax| over the output and the three grads (no dropout, the same bf16
  inputs), each relative to the largest |softmax| value of that tensor."""
  worst = 0.0
  for a, b in zip(ref, flash):
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    worst = max(worst, float(np.abs(a - b).max() / (np.abs(a).max() + 1e-9)))
  return worst


def run(args) -> dict:
  configs = parse_configs(args.configs)
  cases = {"self": (args.lq, True, args.dropout), "cross": (args.lk, False, 0.0)}
  key = jax.random.key(1, impl="rbg")
  best = {}
  for case, (lk, causal, rate) in cases.items():
    q, k, v, g, mask = inputs(args.batch, args.lq, lk, args.heads, args.dim, causal)
    flops = 12 * args.batch * args.heads * args.lq * lk * args.dim
    conf = dict(case=case, batch=args.batch, lq=args.lq, lk=lk, heads=args.heads, dim=args.dim,
                causal=causal, dropout=rate, dtype="bfloat16", iters=args.iters)
    row = lambda metric, value, unit, c: results.append(
        "attention", metric, value, unit, backend=jax.default_backend(), num_envs=args.batch,
        config=c, path=args.results)
    base = time_step(step_fn("softmax", mask, rate)[0], (q, k, v, g, key), args.iters)
    ref = outputs_and_grads(step_fn("softmax", mask, 0.0), q, k, v, g)  # once per case
    row(f"{case} softmax fwd+bwd", base * 1e3, "ms", dict(conf, impl="softmax"))
    print(f"[attention] {case} softmax: {base * 1e3:.2f} ms ({flops / base / 1e12:.1f} TFLOP/s)",
          flush=True)
    for cfg in configs:
      c = dict(conf, impl="flash", block_q=cfg[0], block_k=cfg[1], num_warps=cfg[2])
      try:
        t = time_step(step_fn("flash", mask, rate, cfg)[0], (q, k, v, g, key), args.iters)
        dev = deviation(ref, outputs_and_grads(step_fn("flash", mask, 0.0, cfg), q, k, v, g))
      except Exception as e:  # a config Triton rejects: say so and go on
        print(f"[attention] {case} flash {cfg}: failed: {type(e).__name__}: {str(e)[:300]}",
              flush=True)
        continue
      row(f"{case} flash fwd+bwd", t * 1e3, "ms", c)
      row(f"{case} flash speed-up over softmax", base / t, "x", c)
      row(f"{case} flash max deviation from softmax", dev, "fraction", c)
      print(f"[attention] {case} flash {cfg}: {t * 1e3:.2f} ms ({flops / t / 1e12:.1f} TFLOP/s, "
            f"{base / t:.2f}x softmax), deviation {dev:.2e}", flush=True)
      if case not in best or t < best[case][1]:
        best[case] = (cfg, t)
  for case, (cfg, t) in best.items():
    print(f"[attention] fastest flash for {case}: {'x'.join(map(str, cfg))} ({t * 1e3:.2f} ms)")
  return best


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m benchmarks.attention",
                              description=__doc__.split("\n")[0])
  p.add_argument("--batch", type=int, default=128)
  p.add_argument("--lq", type=int, default=152, help="history tokens (queries; self keys)")
  p.add_argument("--lk", type=int, default=256, help="prompt slots (cross-attention keys)")
  p.add_argument("--heads", type=int, default=24)
  p.add_argument("--dim", type=int, default=32, help="head dim (a multiple of 16)")
  p.add_argument("--dropout", type=float, default=0.1, help="self-attention weight dropout")
  p.add_argument("--configs", default="64x64x4,128x64x4,64x128x4,128x128x8,64x64x8,32x64x2",
                 help="flash settings <block_q>x<block_k>x<num_warps>, comma-separated")
  p.add_argument("--iters", type=int, default=20)
  p.add_argument("--results", default=results.RESULTS, help="CSV the rows are appended to")
  a = p.parse_args(argv)
  try:
    parse_configs(a.configs)
  except ValueError as e:
    p.error(str(e))
  if a.dim % 16:
    p.error(f"--dim must be a multiple of 16 (got {a.dim})")
  print(f"benchmarks.attention on {results.device_name()} ({jax.default_backend()})", flush=True)
  run(a)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
