"""Tests of the benchmark machinery of benchmarks/model.py and benchmarks/train.py: the matmul-FLOP
count (against hand counts), the peak table, the timed loop's budget, and one tiny end-to-end run
of each benchmark on the CPU writing rows to a temporary CSV (never to benchmarks/results.csv)."""
import csv
import json
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn

from benchmarks import model as bm
from models import controller

pytestmark = pytest.mark.timeout(900)


def test_dense_and_grad_flops_match_hand_counts():
  w1, w2, x = jnp.ones((64, 128)), jnp.ones((128, 32)), jnp.ones((10, 64))
  f = lambda w1, w2, x: jnp.sum(jnp.tanh(x @ w1) @ w2)
  fwd = 2 * 10 * (64 * 128 + 128 * 32)
  assert bm.matmul_flops(f, w1, w2, x) == fwd
  # weight grads of both layers + the input grad of the second: 3 * fwd minus dL/dx of layer 1
  assert bm.matmul_flops(jax.grad(f, argnums=(0, 1)), w1, w2, x) == 3 * fwd - 2 * 10 * 64 * 128
  assert bm.matmul_flops(jax.grad(f, argnums=(0, 1, 2)), w1, w2, x) == 3 * fwd


def test_batched_einsum_conv_nested_jit_and_scan():
  a, b = jnp.ones((5, 7, 16, 4)), jnp.ones((5, 9, 16, 4))
  assert bm.matmul_flops(lambda a, b: jnp.einsum("bqhd,bkhd->bhqk", a, b), a, b) == 2 * 5 * 16 * 7 * 9 * 4
  conv = nn.Conv(8, (4, 4), strides=4, padding="VALID", use_bias=False)
  im = jnp.ones((3, 32, 32, 3))
  p = conv.init(jax.random.key(0), im)
  assert bm.matmul_flops(lambda p, x: conv.apply(p, x), p, im) == 2 * 3 * 8 * 8 * 8 * 4 * 4 * 3
  w = jnp.ones((16, 16))
  inner = jax.jit(lambda x: x @ w)
  assert bm.matmul_flops(lambda x: inner(inner(x)), jnp.ones((2, 16))) == 2 * 2 * 2 * 16 * 16
  body = lambda c, _: (c @ w, None)
  scanned = lambda c: jax.lax.scan(body, c, None, length=6)[0]
  assert bm.matmul_flops(scanned, jnp.ones((3, 16))) == 6 * 2 * 3 * 16 * 16


def test_flops_by_module_splits_modules_and_directions():
  class Two(nn.Module):
    @nn.compact
    def __call__(self, x):
      return nn.Dense(32, use_bias=False, name="b")(nn.Dense(16, use_bias=False, name="a")(x))

  m, x = Two(), jnp.ones((4, 8))
  p = m.init(jax.random.key(0), x)
  loss = lambda p, x: jnp.sum(m.apply(p, x))
  jx = jax.make_jaxpr(jax.grad(loss))(p, x).jaxpr
  by = bm.matmul_flops_by_module(jx, depth=2)
  fa, fb = 2 * 4 * 8 * 16, 2 * 4 * 16 * 32
  assert by[("Two/a", "fwd")] == fa and by[("Two/b", "fwd")] == fb
  assert by[("Two/a", "bwd")] == fa and by[("Two/b", "bwd")] == 2 * fb  # dW; dx only for b
  assert sum(by.values()) == bm.jaxpr_matmul_flops(jx)


def test_dce_drops_unused_matmuls():
  from benchmarks.train import dce_matmul_flops
  x = jnp.ones((8, 8))
  jaxpr = jax.make_jaxpr(lambda x: (x @ x, 0 * jnp.sum(x)))(x).jaxpr
  assert dce_matmul_flops(jaxpr) == 2 * 8 ** 3
  dead = jax.make_jaxpr(lambda x: (jnp.zeros_like(x @ x), jnp.sum(x)))(x).jaxpr
  assert bm.jaxpr_matmul_flops(dead) == 2 * 8 ** 3 and dce_matmul_flops(dead) == 0


@pytest.mark.parametrize("kind,peak", [("NVIDIA H100 80GB HBM3", 989e12), ("NVIDIA H200", 989e12),
                                       ("NVIDIA H100 PCIe", 756e12), ("NVIDIA A100-SXM4-80GB", 312e12),
                                       ("cpu", None), ("TPU v5 lite", None)])
def test_peak_by_device_kind(kind, peak):
  assert bm.peak_flops(types.SimpleNamespace(device_kind=kind)) == peak


def test_timed_loop_stops_at_budget_and_iters():
  calls = []

  def slow():
    calls.append(1)
    time.sleep(0.05)
    return jnp.zeros(())

  per, n = bm.timed_loop(slow, warmup=1, iters=100, budget_s=0.2)
  assert 2 <= n < 10 and len(calls) == n + 1 and 0.04 < per < 0.2
  calls.clear()
  _, n = bm.timed_loop(slow, warmup=0, iters=3, budget_s=100.0)
  assert n == 3 and len(calls) == 3


def read_rows(path):
  with open(path) as f:
    return list(csv.DictReader(f))


def test_model_benchmark_end_to_end_tiny(tmp_path):
  out = tmp_path / "rows.csv"
  bm.main(["--sizes", "2M", "--batch", "2", "--steps", "2", "--objects", "2", "--prompt-words",
           "6", "--prompt-images", "1", "--prompt-objects", "2", "--prompt-len", "0", "--lm",
           "tiny", "--quick", "--iters", "2", "--warmup", "1", "--results", str(out)])
  rows = read_rows(out)
  assert {r["metric"] for r in rows} == {"samples_per_s", "step_time", "compile_time"}  # no CPU peak
  conf = json.loads(rows[0]["config"])
  assert conf["size"] == "2M" and conf["matmul_flops_per_step"] > 0 and conf["lm"] == "tiny-random"
  assert float(next(r for r in rows if r["metric"] == "samples_per_s")["value"]) > 0


def test_model_benchmark_rejects_unknown_size():
  with pytest.raises(SystemExit):
    bm.main(["--sizes", "3M"])


# ----------------------------------------------------------------------------- attention A/B

def _controller_inputs(e=16, length=7, lp=5, seed=4):
  rng = np.random.default_rng(seed)
  x = jnp.asarray(rng.normal(size=(2, length, e)), jnp.float32)
  prompt = jnp.asarray(rng.normal(size=(2, lp, e)), jnp.float32)
  mask = jnp.asarray(rng.random((2, length)) > 0.3).at[:, 0].set(False)  # query 0: past masked
  pmask = jnp.asarray(rng.random((2, lp)) > 0.3).at[:, 0].set(True)
  pos = jnp.asarray(rng.integers(0, 10, (2, length)))
  return x, mask, pos, prompt, pmask


# slow-marked (23 + ~15 s of the fresh-clone CI, session 19): "xla" is an A/B option; the decode
# and GPTStack test below keeps it in CI
@pytest.mark.slow
@pytest.mark.parametrize("dtype,tol", [(jnp.float32, 1e-5), (jnp.bfloat16, 1e-2)])
def test_xla_attention_matches_softmax_outputs_and_grads(dtype, tol):
  x, mask, pos, prompt, pmask = _controller_inputs()
  mods = {a: controller.XAttnGPT(16, 2, 2, 2, dtype=dtype, attention=a) for a in ("softmax", "xla")}
  params = mods["softmax"].init(jax.random.key(0), x, mask, pos, prompt, pmask)

  def loss(p, x, attention):
    out = mods[attention].apply(p, x, mask, pos, prompt, pmask).astype(jnp.float32)
    return jnp.sum(jnp.sin(out)), out

  grads = {a: jax.grad(loss, argnums=(0, 1), has_aux=True)(params, x, a) for a in mods}
  (g_ref, out_ref), (g_xla, out_xla) = grads["softmax"], grads["xla"]
  assert np.isfinite(np.asarray(out_xla)).all()
  np.testing.assert_allclose(np.asarray(out_xla), np.asarray(out_ref), atol=tol, rtol=tol)
  for a, b in zip(jax.tree.leaves(g_xla), jax.tree.leaves(g_ref)):
    scale = float(np.abs(np.asarray(b)).max()) + 1e-6
    np.testing.assert_allclose(np.asarray(a) / scale, np.asarray(b) / scale, atol=tol)


def test_xla_attention_decode_and_gpt_stack_match_softmax():
  x, mask, pos, prompt, pmask = _controller_inputs()
  ref, xla = (controller.XAttnGPT(16, 1, 2, 2, attention=a) for a in ("softmax", "xla"))
  params = ref.init(jax.random.key(0), x, mask, pos, prompt, pmask)

  def decode(mod):
    cache = mod.apply(params, prompt, pmask, 8, method=mod.init_cache)
    out, _ = mod.apply(params, x[:, :3], mask[:, :3], pos[:, :3], cache, method=mod.decode)
    return np.asarray(out)

  np.testing.assert_allclose(decode(xla), decode(ref), atol=2e-5)
  g_ref, g_xla = (controller.GPTStack(16, 2, 2, attention=a) for a in ("softmax", "xla"))
  p = g_ref.init(jax.random.key(1), x, mask, pos)
  np.testing.assert_allclose(np.asarray(g_xla.apply(p, x, mask, pos)),
                             np.asarray(g_ref.apply(p, x, mask, pos)), atol=2e-5)


def test_attention_option_errors():
  with pytest.raises(ValueError, match=r"'ring'.*\['softmax', 'xla', 'cudnn', 'flash'\]"):
    controller.XAttnGPT(16, 1, 2, 2, attention="ring")
  with pytest.raises(ValueError, match="ring"):
    controller.GPTStack(16, 1, 2, attention="ring")
  x, mask, pos, _, _ = _controller_inputs()
  mod = controller.GPTStack(16, 1, 2, dropout=0.1, attention="xla")
  p = mod.init(jax.random.key(0), x, mask, pos)
  mod.apply(p, x, mask, pos, deterministic=True)  # no dropout: fine
  with pytest.raises(ValueError, match="no attention-weight dropout"):
    mod.apply(p, x, mask, pos, deterministic=False, rngs={"dropout": jax.random.key(1)})
  no_drop = controller.GPTStack(16, 1, 2, dropout=0.0, attention="xla")
  no_drop.apply(p, x, mask, pos, deterministic=False, rngs={"dropout": jax.random.key(1)})


# slow-marked (32 s of the fresh-clone CI, session 19): ModelConfig.attention reaching the policy
# is checked in the slow suite only; test_attention_option_errors keeps the error in CI
@pytest.mark.slow
def test_model_config_attention_reaches_the_policy_and_cli_checks_it(tmp_path):
  """ModelConfig.attention: the whole tiny VIMA policy gives the same outputs with "xla" as with
  "softmax" (deterministic); unknown values and fused attention with dropout are errors."""
  from models import sizes
  with pytest.raises(ValueError, match=r"'ring'.*\['softmax', 'xla', 'cudnn', 'flash'\]"):
    sizes.get_config("vima", "2M", attention="ring")
  batch = bm.make_batch(2, 2, 2, 6, 1, 2, (64, 128), 1000)
  outs = {}
  for att in ("softmax", "xla"):
    cfg = sizes.get_config("vima", "2M", max_prompt_len=8, attention=att, **bm.QUICK)
    from models import baselines
    model = baselines.make_model(cfg, bm.make_lm("tiny", None, jnp.float32)[0])
    params = bm.init_params(model, jax.random.key(0), batch)
    outs[att] = model.apply(params, batch, True)
    if att == "xla":  # the option reached the controller: its dropout guard fires
      with pytest.raises(ValueError, match="no attention-weight dropout"):
        model.apply(params, batch, False, rngs={"dropout": jax.random.key(1)})
  for a, b in zip(jax.tree.leaves(outs["softmax"]), jax.tree.leaves(outs["xla"])):
    np.testing.assert_allclose(np.asarray(a, np.float32), np.asarray(b, np.float32), atol=1e-5)
  with pytest.raises(SystemExit):
    bm.main(["--sizes", "2M", "--attention", "xla", "--dropout", "rbg"])
  with pytest.raises(SystemExit):
    bm.main(["--sizes", "2M", "--attention", "ring"])


# slow-marked (35 s of the fresh-clone CI, session 19); tests/test_flash_attention.py checks the
# kernels against softmax in CI
@pytest.mark.slow
def test_flash_attention_matches_softmax_through_the_controller():
  """attention="flash" (Pallas kernels, interpreted on the CPU): the same XAttnGPT outputs and
  gradients as "softmax" without dropout, the same KV-cache decode and GPT stack, and the same
  matmul FLOPs in benchmarks.model's count (the kernels declare the einsums' FLOPs)."""
  x, mask, pos, prompt, pmask = _controller_inputs(e=32, length=19, lp=11)
  mods = {a: controller.XAttnGPT(32, 2, 2, 2, attention=a) for a in ("softmax", "flash")}
  params = mods["softmax"].init(jax.random.key(0), x, mask, pos, prompt, pmask)

  def loss(p, x, attention):
    out = mods[attention].apply(p, x, mask, pos, prompt, pmask)
    return jnp.sum(jnp.sin(out)), out

  grad = {a: jax.grad(loss, argnums=(0, 1), has_aux=True) for a in mods}
  (g_ref, out_ref), (g_fl, out_fl) = (grad[a](params, x, a) for a in ("softmax", "flash"))
  np.testing.assert_allclose(np.asarray(out_fl), np.asarray(out_ref), atol=2e-5, rtol=2e-5)
  for a, b in zip(jax.tree.leaves(g_fl), jax.tree.leaves(g_ref)):
    scale = float(np.abs(np.asarray(b)).max()) + 1e-6
    np.testing.assert_allclose(np.asarray(a) / scale, np.asarray(b) / scale, atol=2e-5)
  flops = {a: bm.matmul_flops(lambda p, x, a=a: grad[a](p, x, a)[0], params, x) for a in mods}
  assert flops["flash"] == flops["softmax"] > 0

  def decode(mod):
    cache = mod.apply(params, prompt, pmask, 24, method=mod.init_cache)
    out, _ = mod.apply(params, x[:, :5], mask[:, :5], pos[:, :5], cache, method=mod.decode)
    return np.asarray(out)

  np.testing.assert_allclose(decode(mods["flash"]), decode(mods["softmax"]), atol=2e-5)
  g_ref, g_fl = (controller.GPTStack(32, 1, 2, attention=a) for a in ("softmax", "flash"))
  p = g_ref.init(jax.random.key(1), x, mask, pos)
  np.testing.assert_allclose(np.asarray(g_fl.apply(p, x, mask, pos)),
                             np.asarray(g_ref.apply(p, x, mask, pos)), atol=2e-5)


def test_flash_attention_dropout_runs_in_the_controller():
  """With dropout on, "flash" draws the attention-weight dropout from the module's "dropout" rng:
  finite, reproducible for one key, different for another, and different from no dropout."""
  x, mask, pos, _, _ = _controller_inputs(e=32, length=19)
  mod = controller.GPTStack(32, 1, 2, dropout=0.1, attention="flash")
  p = mod.init(jax.random.key(0), x, mask, pos)
  run = lambda seed: np.asarray(mod.apply(p, x, mask, pos, deterministic=False,
                                          rngs={"dropout": jax.random.key(seed)}))
  a, b, c = run(1), run(1), run(2)
  assert np.isfinite(a).all()
  np.testing.assert_array_equal(a, b)
  assert np.abs(a - c).max() > 1e-3
  assert np.abs(a - np.asarray(mod.apply(p, x, mask, pos))).max() > 1e-3
