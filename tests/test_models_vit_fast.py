"""The crop/frame ViT's two evaluation levers (models.obj_encoder): attention over its few tokens as
broadcast products (`few_token_attention`, ViT attention="elementwise") instead of flax's batched
einsums, and the patch convolution as patchify + one dense GEMM (`PatchEmbed`, patch_embed="dense")
instead of nn.Conv. Same parameters (tree, names, shapes, initial draws) and the same outputs and
gradients (float32: ~1e-6; bfloat16: as far from float32 as the old path), and the compiled
forward+backward has no batched dot and no convolution left (the old path has both)."""
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn

from models import sizes
from models.obj_encoder import ObjectEncoder, PatchEmbed, ViT, few_token_attention

pytestmark = pytest.mark.timeout(900)  # jaxlib 0.10.2 on the CPU can hang (stack-probe notes)
F32_TOL = 2e-5  # relative to the largest value compared
BF16_TOL = 3e-2  # tests/test_flash_attention.py's bf16 tolerance


def rel_err(a, b, scale=None):
  a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
  return float(np.abs(a - b).max() / (scale if scale is not None else np.abs(b).max()))


def tree_rel_err(ga, gb):
  """Largest |difference| over all leaves, relative to the largest |gradient| of all leaves (some
  leaves are zero in exact arithmetic, e.g. a key bias under softmax)."""
  scale = max(float(np.abs(np.asarray(x, np.float64)).max()) for x in jax.tree.leaves(gb))
  return max(rel_err(x, y, scale) for x, y in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)))


@pytest.mark.parametrize("lq,lk", [(5, 5), (1, 5), (9, 9)])
def test_few_token_attention_matches_flax(lq, lk):
  ks = jax.random.split(jax.random.key(0), 4)
  q = jax.random.normal(ks[0], (3, 2, lq, 4, 16))
  k = jax.random.normal(ks[1], (3, 2, lk, 4, 16))
  v = jax.random.normal(ks[2], (3, 2, lk, 4, 16))
  ref = nn.dot_product_attention(q, k, v)
  out = few_token_attention(q, k, v)
  assert out.shape == ref.shape and out.dtype == ref.dtype
  assert rel_err(out, ref) < F32_TOL
  w = jax.random.normal(ks[3], ref.shape)
  gr = jax.grad(lambda *a: jnp.sum(w * nn.dot_product_attention(*a)), (0, 1, 2))(q, k, v)
  go = jax.grad(lambda *a: jnp.sum(w * few_token_attention(*a)), (0, 1, 2))(q, k, v)
  assert tree_rel_err(go, gr) < F32_TOL
  # bf16 inputs: the result comes back in bf16, no farther from the f32 value than flax's
  qb, kb, vb = (x.astype(jnp.bfloat16) for x in (q, k, v))
  exact = nn.dot_product_attention(*(x.astype(jnp.float32) for x in (qb, kb, vb)))
  new, old = few_token_attention(qb, kb, vb), nn.dot_product_attention(qb, kb, vb)
  assert new.dtype == jnp.bfloat16
  assert rel_err(new, exact) <= max(rel_err(old, exact), 1e-2)


@pytest.mark.parametrize("hw,patch", [((32, 32), 16), ((35, 50), 16), ((64, 128), 32)])
def test_patch_embed_matches_conv(hw, patch):
  """Same parameter (name, shape, draw) as nn.Conv(VALID, stride = kernel = patch, no bias),
  same patches in the same row-major order, also where the size leaves a remainder."""
  x = jax.random.normal(jax.random.key(0), (3, *hw, 3))
  conv = nn.Conv(8, (patch, patch), strides=patch, padding="VALID", use_bias=False)
  dense = PatchEmbed(8, patch, kernel_init=nn.initializers.lecun_normal())
  pc, pd = conv.init(jax.random.key(1), x), dense.init(jax.random.key(1), x)
  assert jax.tree.structure(pc) == jax.tree.structure(pd)
  np.testing.assert_array_equal(pc["params"]["kernel"], pd["params"]["kernel"])
  ref = conv.apply(pc, x).reshape(3, -1, 8)
  out = dense.apply(pc, x)
  assert out.shape == ref.shape == (3, (hw[0] // patch) * (hw[1] // patch), 8)
  assert rel_err(out, ref) < F32_TOL
  w = jax.random.normal(jax.random.key(2), ref.shape)
  gc = jax.grad(lambda p: jnp.sum(w * conv.apply(p, x).reshape(3, -1, 8)))(pc)
  gd = jax.grad(lambda p: jnp.sum(w * dense.apply(p, x)))(pc)
  assert tree_rel_err(gd, gc) < F32_TOL


def vit_pair(dtype, pool="cls"):
  mk = lambda att, pe: ViT(64, 3, 4, out_dim=48, pool=pool, dtype=dtype, attention=att,
                           patch_embed=pe)
  return mk("elementwise", "dense"), mk("einsum", "conv")


# slow-marked (cls 43 s, patches ~20 s of the fresh-clone CI): the levers are the default path,
# which every policy test runs in CI; this checks them against the old einsum/conv path
@pytest.mark.slow
@pytest.mark.parametrize("pool", ["cls", "patches"])
def test_vit_levers_same_params_outputs_grads(pool):
  x = jax.random.normal(jax.random.key(0), (6, 32, 32, 3))
  new, old = vit_pair(jnp.float32, pool)
  p = new.init(jax.random.key(1), x)
  p_old = old.init(jax.random.key(1), x)  # the same tree and the same draws
  assert jax.tree.structure(p) == jax.tree.structure(p_old)
  for a, b in zip(jax.tree.leaves(p), jax.tree.leaves(p_old)):
    np.testing.assert_array_equal(a, b)
  assert rel_err(new.apply(p, x), old.apply(p, x)) < F32_TOL
  loss = lambda m, dt: (lambda pp: jnp.sum(jnp.sin(m.apply(pp, x.astype(dt)).astype(jnp.float32))))
  g_new, g_old = jax.grad(loss(new, jnp.float32))(p), jax.grad(loss(old, jnp.float32))(p)
  assert tree_rel_err(g_new, g_old) < F32_TOL
  # bf16 compute: new and old alike within bf16 rounding of the float32 values
  new16, old16 = vit_pair(jnp.bfloat16, pool)
  ref = old.apply(p, x)
  y_new, y_old = new16.apply(p, x.astype(jnp.bfloat16)), old16.apply(p, x.astype(jnp.bfloat16))
  assert rel_err(y_new, ref) < BF16_TOL and rel_err(y_old, ref) < BF16_TOL
  g16 = jax.grad(loss(new16, jnp.bfloat16))(p)
  g16_old = jax.grad(loss(old16, jnp.bfloat16))(p)
  assert tree_rel_err(g16, g_old) < max(2 * tree_rel_err(g16_old, g_old), BF16_TOL)


def lowered_fwd_bwd(model, x):
  params = jax.eval_shape(lambda: model.init(jax.random.key(0), x))
  f = jax.jit(jax.value_and_grad(lambda p: jnp.sum(model.apply(p, x).astype(jnp.float32))))
  return f.lower(params)


def test_vit_fast_path_has_no_batched_dot_and_no_convolution():
  """The fwd+bwd of the crop ViT's shape (32x32 crops, 2x2 patches + class token): the old path
  has batched dots (the per-head score/value einsums) and convolutions, the new one neither (its
  dots are the projections, patch GEMM included), in the StableHLO and, on the CPU, in the
  compiled HLO (XLA's canonicalisation could reintroduce neither)."""
  x = jnp.zeros((4, 32, 32, 3), jnp.bfloat16)
  new, old = vit_pair(jnp.bfloat16)
  count = lambda text, pat: len(re.findall(pat, text))
  low_old, low_new = lowered_fwd_bwd(old, x), lowered_fwd_bwd(new, x)
  st_batched, st_conv = r"stablehlo\.dot_general[^\n]*batching_dims", r"stablehlo\.convolution"
  st_old, st_new = low_old.as_text(), low_new.as_text()
  assert count(st_old, st_batched) > 0 and count(st_old, st_conv) > 0  # the check can fail
  assert count(st_new, st_batched) == 0 and count(st_new, st_conv) == 0
  assert count(st_new, r"stablehlo\.dot_general") > 0
  if jax.default_backend() == "cpu":  # GPU HLO has GEMM custom-calls instead of dots
    batched, conv = r"= \S+ dot\([^\n]*lhs_batch_dims", r"= \S+ convolution\("
    text_old, text_new = low_old.compile().as_text(), low_new.compile().as_text()
    assert count(text_old, batched) > 0 and count(text_old, conv) > 0
    assert count(text_new, batched) == 0 and count(text_new, conv) == 0


def test_config_fields_reach_the_object_encoder():
  cfg = sizes.get_config("vima", "2M")
  assert (cfg.vit_attention, cfg.patch_embed) == ("elementwise", "dense")  # default on
  with pytest.raises(ValueError, match="vit_attention"):
    sizes.get_config("vima", "2M", vit_attention="fast")
  with pytest.raises(ValueError, match="patch_embed"):
    sizes.get_config("vima", "2M", patch_embed="fft")
  rng = np.random.default_rng(0)
  crops = jnp.asarray(rng.integers(0, 256, (2, 2, 3, 3, 32, 32)), jnp.uint8)
  bbox = jnp.asarray(rng.integers(0, 128, (2, 2, 3, 4)), jnp.int32)
  mask = jnp.ones((2, 2, 3), bool)
  mk = lambda att, pe: ObjectEncoder(16, 32, 2, 2, 32, 16, vit_attention=att, patch_embed=pe)
  new, old = mk("elementwise", "dense"), mk("einsum", "conv")
  p = new.init(jax.random.key(0), crops, bbox, mask)
  assert jax.tree.structure(p) == jax.tree.structure(old.init(jax.random.key(0), crops, bbox, mask))
  a, b = new.apply(p, crops, bbox, mask)[0], old.apply(p, crops, bbox, mask)[0]
  assert rel_err(a, b) < F32_TOL
  with pytest.raises(ValueError, match="ViT attention"):
    mk("fast", "dense").init(jax.random.key(0), crops, bbox, mask)


@pytest.mark.slow  # ~48 s in CI; the ViT-level tests above check each lever's values
def test_policy_outputs_and_grads_same_with_either_vit_path():
  """The whole (tiny) VIMA policy, float32: logits and the loss gradient of the default ViT
  evaluation match vit_attention="einsum", patch_embed="conv" (same params)."""
  import dataclasses
  from benchmarks import model as bm
  from models import baselines
  from models.vima import loss_fn
  batch = bm.make_batch(2, 2, 2, 6, 1, 2, (64, 128), 1000)
  cfg = sizes.get_config("vima", "2M", max_prompt_len=8, **bm.QUICK)
  lm = bm.make_lm("tiny", None, jnp.float32)[0]
  new = baselines.make_model(cfg, lm)
  old = baselines.make_model(dataclasses.replace(cfg, vit_attention="einsum", patch_embed="conv"),
                             lm)
  params = bm.init_params(new, jax.random.key(0), batch)
  a, b = new.apply(params, batch, True), old.apply(params, batch, True)
  for x, y in zip(a, b):
    assert rel_err(x, y) < F32_TOL
  grad = lambda m: jax.grad(lambda p: loss_fn(m.apply(p, batch, True), batch)[0])(params)
  assert tree_rel_err(grad(new), grad(old)) < F32_TOL


@pytest.mark.slow  # ~40 s in CI; an A/B flag, off by default
def test_single_vit_pass_same_values_and_one_vit_call():
  """cfg.vit_single_pass (an A/B flag, default off): VIMAPolicy encodes the prompt's and the observations' crops
  with one ViT call (ObjectEncoder.encode_many): same param tree, same logits and gradients as
  one call each (float32), and the traced forward has half the ViT patch-embedding dots."""
  import dataclasses
  from benchmarks import model as bm
  from models import baselines
  from models.vima import loss_fn
  batch = bm.make_batch(2, 2, 2, 6, 1, 2, (64, 128), 1000)
  cfg = sizes.get_config("vima", "2M", max_prompt_len=8, **bm.QUICK)
  assert not cfg.vit_single_pass
  lm = bm.make_lm("tiny", None, jnp.float32)[0]
  one = baselines.make_model(dataclasses.replace(cfg, vit_single_pass=True), lm)
  two = baselines.make_model(cfg, lm)
  params = bm.init_params(one, jax.random.key(0), batch)
  assert jax.tree.structure(params) == jax.tree.structure(
      jax.eval_shape(lambda: two.init(jax.random.key(0), batch)))
  for x, y in zip(one.apply(params, batch, True), two.apply(params, batch, True)):
    assert rel_err(x, y) < F32_TOL
  grad = lambda m: jax.grad(lambda p: loss_fn(m.apply(p, batch, True), batch)[0])(params)
  assert tree_rel_err(grad(one), grad(two)) < F32_TOL

  def patch_dots(m):
    jaxpr = jax.make_jaxpr(lambda p: m.apply(p, batch, True))(params).jaxpr
    return sum(1 for e in jaxpr.eqns if e.primitive.name == "dot_general"
               and "vit/conv1" in str(e.source_info.name_stack))
  assert (patch_dots(one), patch_dots(two)) == (1, 2)
