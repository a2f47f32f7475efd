"""Tests of the VIMA agent and baselines (models/): discretisation, crops, sizes, VIMA invariances
(causality, padding), KV-cache decoding, and forward/backward of every baseline. Small configs on
the CPU with a tiny stand-in language model (random weights, width 32) defined here."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn

from models import action as act
from models import baselines, controller, sizes
from models.obj_encoder import encoder_inputs
from models.vima import (IMAGE, WORD, Batch, Images, Prompt, VIMAPolicy, assemble_prompt,
                         check_prompt_fits, loss_fn, make_prompt_layout)


class TinyLM(nn.Module):
  """Stand-in with the language-model interface: embed(ids), encode(embeds, mask, det), width.

  Positions are the running count of valid tokens, so masked (padding) slots anywhere do not
  change the encoding of real tokens (the real BERT/T5 see raw slot positions instead).
  """

  vocab: int = 40

  @property
  def width(self):
    return 32

  def setup(self):
    self.emb = nn.Embed(self.vocab, 32)
    self.pos = nn.Embed(128, 32)
    self.attn = nn.MultiHeadDotProductAttention(2, dropout_rate=0.1)
    self.ln = nn.LayerNorm()

  def embed(self, ids):
    return self.emb(ids)

  def encode(self, x, mask, deterministic=True):
    x = x + self.pos(jnp.maximum(jnp.cumsum(mask, -1) - 1, 0))
    return self.ln(x + self.attn(x, x, mask=mask[:, None, None, :], deterministic=deterministic))


pytestmark = pytest.mark.timeout(900)  # jaxlib 0.10.2 on the CPU can hang (stack-probe notes)
SMALL = dict(vit_width=32, vit_layers=1, vit_heads=2, vit_output_dim=32, bbox_hidden=16,
             max_prompt_len=24, embed_dim=64, xattn_heads=2, sattn_heads=2, n_layers=2,
             action_hidden=16, head_hidden=16, frame_hw=(32, 64), perceiver_blocks=2,
             perceiver_self_per_block=1)
B, T, N, NP, P, ITEMS = 2, 4, 2, 1, 2, 8


def fast_init(model, *args, seed=0):
  """Random params with the model's tree (from jax.eval_shape), filled on the host.

  Compiling `model.init` costs minutes on the shared 2-core CPU; the invariance tests need some
  well-scaled random weights, not the exact §6.8 distributions (those are built by `init`, which
  test_param_counts traces and benchmarks/model.py runs).
  """
  shapes = jax.eval_shape(model.init, jax.random.key(0), *args)
  rng = np.random.default_rng(seed)

  def fill(path, s):
    name = str(path[-1])
    if "scale" in name:
      return jnp.asarray(1 + 0.1 * rng.normal(size=s.shape), s.dtype)
    if "bias" in name or len(s.shape) < 2:
      return jnp.asarray(0.05 * rng.normal(size=s.shape), s.dtype)
    return jnp.asarray(rng.normal(size=s.shape) / np.sqrt(np.prod(s.shape[:-1])), s.dtype)

  return jax.tree_util.tree_map_with_path(fill, shapes)


def make_batch(seed=0, n_obj=N, n_prompt_obj=NP, extra_items=0, frames=False):
  """A random batch; the last top-view slot of every step is padding (see test_padding_objects)."""
  rng = np.random.default_rng(seed)

  def images(lead, n, pad_last_top):
    mask = rng.random((*lead, 2, n)) > 0.3
    mask[..., 0, 0] = True  # the first front object is always visible
    if pad_last_top:
      mask[..., 1, -1] = False
    crops = rng.integers(0, 256, (*lead, 2, n, 3, 32, 32)).astype(np.uint8) * mask[..., None, None, None]
    bbox = rng.integers(0, 128, (*lead, 2, n, 4)).astype(np.int32) * mask[..., None]
    rgb = rng.integers(0, 256, (*lead, 2, 3, 32, 64)).astype(np.uint8) if frames else None
    return Images(jnp.asarray(crops), jnp.asarray(bbox), jnp.asarray(mask),
                  None if rgb is None else jnp.asarray(rgb))

  rows = [make_prompt_layout([3, "a", 5, 7, "b", 1], ITEMS + extra_items, {"a": 0, "b": 1}),
          make_prompt_layout([("image", 1), ("word", 9), ("word", 1)], ITEMS + extra_items)]
  prompt = Prompt(*[jnp.asarray(np.stack([r[i] for r in rows])) for i in range(3)],
                  images=images((B, P), n_prompt_obj, False))
  return Batch(prompt, images((B, T), n_obj, True), jnp.asarray(rng.integers(0, 2, (B, T))),
               jnp.asarray(rng.integers(0, 50, (B, T, 12)), jnp.int32), jnp.ones((B, T), bool))


def pad_objects(images: Images, extra: int) -> Images:
  """Appends `extra` padding slots (zero crop, zero box, mask False) to every view."""
  pad = lambda x: jnp.concatenate([x, jnp.zeros((*x.shape[:-x.ndim + images.obj_mask.ndim - 1],
                                                  extra, *x.shape[images.obj_mask.ndim:]),
                                                 x.dtype)], images.obj_mask.ndim - 1)
  return Images(pad(images.crops), pad(images.bbox), pad(images.obj_mask), images.rgb)


# ----------------------------------------------------------------------------- discretisation
def test_bucketize_edges_and_boundaries():
  for n in (50, 100):
    bnd = act.boundaries(n)
    u = np.zeros((n, 12), np.float32)
    col = act.N_BINS.index(n)
    u[:, col] = bnd
    k = np.asarray(act.discretize(jnp.asarray(u)))[:, col]
    np.testing.assert_array_equal(k, np.arange(n))  # exact boundary k/(n-1) -> k (left-closed)
    above = np.nextafter(bnd[:-1], np.float32(2))
    above[0] = 1e-6  # nextafter(0) is a denormal, flushed to zero by XLA
    u[:-1, col] = above
    k = np.asarray(act.discretize(jnp.asarray(u)))[:-1, col]
    np.testing.assert_array_equal(k, np.arange(1, n))  # just above a boundary -> next bin
  ends = np.asarray(act.discretize(jnp.asarray(np.stack([np.zeros(12), np.ones(12),
                                                         np.full(12, 1.5), np.full(12, -0.2)]))))
  np.testing.assert_array_equal(ends[0], 0)
  np.testing.assert_array_equal(ends[1], np.asarray(act.N_BINS) - 1)
  np.testing.assert_array_equal(ends[2], np.asarray(act.N_BINS) - 1)  # clipped
  np.testing.assert_array_equal(ends[3], 0)


def test_discretize_is_ceil_and_round_trip():
  rng = np.random.default_rng(0)
  u = rng.random((500, 12)).astype(np.float32)
  k = np.asarray(act.discretize(jnp.asarray(u)))
  n = np.asarray(act.N_BINS)
  np.testing.assert_array_equal(k, np.ceil(u.astype(np.float64) * (n - 1)).astype(int))
  back = np.asarray(act.undiscretize(jnp.asarray(k)))
  np.testing.assert_allclose(back, k / n)
  assert np.all(np.abs(back - u) < 1.0 / n)  # the code's 1/(n-1) vs 1/n grids
  np.testing.assert_allclose(np.asarray(act.undiscretize(jnp.asarray(n - 1))), 1 - 1 / n)
  assert np.all(np.asarray(act.discretize(act.undiscretize(jnp.asarray(k)))) <= k)


def test_env_action_round_trip():
  rng = np.random.default_rng(1)
  a = {"pose0_position": rng.uniform([0.25, -0.5], [0.75, 0.5], (64, 2)),
       "pose0_rotation": rng.uniform(-1, 1, (64, 4)),
       "pose1_position": rng.uniform([0.25, -0.5], [0.75, 0.5], (64, 2)),
       "pose1_rotation": rng.uniform(-1, 1, (64, 4))}
  back = act.bins_to_action(act.action_to_bins(a))
  for key in act.ACTION_KEYS:
    span = 0.5 if key.endswith("position") else 2.0
    err = np.abs(np.asarray(back[key]) - a[key])
    assert err.max() < span / 50 + 1e-6, key
  top = act.bins_to_action(jnp.asarray(np.asarray(act.N_BINS) - 1))
  np.testing.assert_allclose(top["pose0_position"], [0.74, 0.49], atol=1e-6)
  np.testing.assert_allclose(top["pose0_rotation"], [0.96] * 4, atol=1e-6)
  with pytest.raises(ValueError, match="pose1_rotation"):
    act.normalize({k: a[k] for k in act.ACTION_KEYS[:3]})
  with pytest.raises(ValueError, match="12"):
    act.discretize(jnp.zeros((3, 11)))


def test_loss_weights_and_mask():
  rng = np.random.default_rng(2)
  logits = tuple(jnp.asarray(rng.normal(size=(2, 3, n)), jnp.float32) for n in act.N_BINS)
  bins = jnp.asarray(rng.integers(0, 50, (2, 3, 12)), jnp.int32)
  mask = jnp.asarray([[True, True, False], [True, False, False]])
  loss, metrics = act.action_loss(logits, bins, mask)
  ce = [-jax.nn.log_softmax(l)[..., None].squeeze(-1) for l in logits]
  per_step = sum(w * -np.take_along_axis(np.asarray(jax.nn.log_softmax(l)), np.asarray(bins)[..., i:i + 1], -1)[..., 0]
                 for i, (w, l) in enumerate(zip(act.LOSS_WEIGHTS, logits)))
  np.testing.assert_allclose(float(loss), per_step[np.asarray(mask)].mean(), rtol=1e-5)
  assert len(ce) == 12 and 0 <= float(metrics["acc/mean"]) <= 1


# ----------------------------------------------------------------------------- crops
def _scene():
  rng = np.random.default_rng(3)
  rgb = rng.integers(0, 256, (128, 256, 3)).astype(np.uint8)  # HWC, as vimajax.data.objects takes
  segm = np.zeros((128, 256), np.uint8)
  segm[10:74, 20:84] = 5  # 64 x 64: integer down-scaling by 2
  segm[80:96, 100:116] = 6  # 16 x 16: up-scaling
  segm[30:40, 150:170] = 7  # 10 x 20: square padding
  segm[100, 200] = 8  # a single pixel: not visible
  return rgb, segm


def test_encoder_inputs_from_data_object_views():
  """The crops come from vimajax.data.objects (one implementation); encoder_inputs only changes
  the layout: HWC -> CHW, int16 -> int32 boxes, masks kept, host and jax alike."""
  from vimajax.data import objects
  rgb, segm = _scene()
  ids = np.array([8, 5, 6, 7, 9])
  view = objects.object_view(rgb, segm, ids, num_slots=5)
  crops, bbox, mask = encoder_inputs(view)
  assert crops.shape == (5, 3, 32, 32) and crops.dtype == np.uint8 and bbox.dtype == np.int32
  np.testing.assert_array_equal(mask, [True, True, True, False, False])  # visible first
  np.testing.assert_array_equal(bbox[0], [(20 + 83) // 2, (10 + 73) // 2, 63, 63])
  np.testing.assert_array_equal(crops.transpose(0, 2, 3, 1), view["crop"])
  src = rgb[10:74, 20:84].astype(np.float64)  # factor 2: each pixel is a rounded 2 x 2 mean
  ref = src.reshape(32, 2, 32, 2, 3).mean((1, 3))
  assert np.abs(crops[0].transpose(1, 2, 0) - ref).max() <= 0.5
  dev = jax.jit(lambda r, s: encoder_inputs(objects.object_view_jax(r, s, ids, 5), jnp))(
      jnp.asarray(rgb), jnp.asarray(segm))
  for h, d in zip((crops, bbox, mask), dev):
    np.testing.assert_array_equal(h, np.asarray(d))
  with pytest.raises(ValueError, match="HWC"):
    encoder_inputs({"crop": crops, "bbox": bbox, "mask": mask})


# ----------------------------------------------------------------------------- prompt assembly
def test_prompt_assembly_order_and_masks():
  batch = make_batch()
  pr = batch.prompt
  words = jnp.arange(B * ITEMS, dtype=jnp.float32).reshape(B, ITEMS, 1) + 1000
  img = jnp.arange(B * P * 3, dtype=jnp.float32).reshape(B, P, 3, 1)
  img_mask = jnp.asarray([[[True, False, True]] * P] * B)
  tok, mask = assemble_prompt(pr, words, img, img_mask, 12)
  # sample 0: w w(a: 3 slots) w w (b: 3 slots) w  -> 1 + 3 + 2 + 3 + 1 = 10 slots
  exp0 = [1000, 0, 1, 2, 1002, 1003, 3, 4, 5, 1005, 0, 0]
  np.testing.assert_array_equal(np.asarray(tok[0, :, 0]), exp0)
  np.testing.assert_array_equal(np.asarray(mask[0]), [1, 1, 0, 1, 1, 1, 1, 0, 1, 1, 0, 0])
  exp1 = [P * 3 + 3, P * 3 + 4, P * 3 + 5, 1009, 1010, 0]
  np.testing.assert_array_equal(np.asarray(tok[1, :6, 0]), exp1)
  check_prompt_fits(pr.item_type, 3, 10)
  with pytest.raises(ValueError, match="max_prompt_len"):
    check_prompt_fits(pr.item_type, 3, 9)
  with pytest.raises(ValueError, match="placeholder"):
    make_prompt_layout([1, "c"], 4, {"a": 0})
  assert int(pr.item_type[0, 1]) == IMAGE and int(pr.item_type[0, 0]) == WORD


# ----------------------------------------------------------------------------- sizes
def test_registry_errors():
  with pytest.raises(ValueError, match="vima"):
    sizes.get_config("vimaa", "2M")
  with pytest.raises(ValueError, match="200M"):
    sizes.get_config("vima", "3M")
  with pytest.raises(ValueError, match="embed_dim"):
    sizes.get_config("vima", "2M", embed_dimm=3)
  with pytest.raises(ValueError, match="gato"):
    baselines.make_model(dataclasses.replace(sizes.get_config(), model="nope"), TinyLM())


def controller_count(model, size):
  """Controller parameters of the real size via jax.eval_shape (no allocation)."""
  cfg = sizes.get_config(model, size)
  e = cfg.embed_dim
  x, m, pos = jnp.zeros((1, 4, e)), jnp.ones((1, 4), bool), jnp.zeros((1, 4), jnp.int32)
  if model in sizes.XATTN_MODELS:
    mod = controller.XAttnGPT(e, cfg.n_layers, cfg.xattn_heads, cfg.sattn_heads)
    fn = lambda c, x, m, pos: c(x, m, pos, c.prompt_features(x, pos), m)
  else:
    mod = controller.GPTStack(e, cfg.n_layers, cfg.sattn_heads)
    fn = lambda c, x, m, pos: c(x, m, pos)
  shapes = jax.eval_shape(lambda k: mod.init(k, x, m, pos, method=fn), jax.random.key(0))
  n = sum(int(np.prod(s.shape)) for s in jax.tree.leaves(shapes))
  return n + (e if model in sizes.SATTN_MODELS else 0)  # + the separator vector


@pytest.mark.parametrize("size", sizes.ALL_SIZES)
def test_param_counts(size):
  n = controller_count("vima", size)
  assert n == sizes.controller_params_formula("vima", size)
  cfg = sizes.get_config("vima", size)
  blocks = n - (cfg.n_positions + cfg.n_prompt_positions) * cfg.embed_dim
  assert abs(blocks / sizes.nominal_params(size) - 1) <= 0.10, (size, blocks)
  g = controller_count("gato", size)
  assert g == sizes.controller_params_formula("gato", size)


def _ref_xattn_gpt(p, x, mask, pos, prompt, pmask, heads):
  """Numpy float64 transcription of spec §6.1-6.3 with the released masks (-1e4 causal fill
  after multiplying by the 0/1 causal matrix, float32.min on padded keys)."""
  f = lambda a: np.asarray(a, np.float64)
  ln = lambda v, q: (v - v.mean(-1, keepdims=True)) / np.sqrt(v.var(-1, keepdims=True) + 1e-5) \
      * f(q["scale"]) + f(q["bias"])
  erf = np.vectorize(math.erf)
  gelu = lambda v: 0.5 * v * (1 + erf(v / np.sqrt(2)))

  def mha(q, k, v, bias):
    b, lq, e = q.shape
    d = e // heads
    sp = lambda a: a.reshape(b, a.shape[1], heads, d).transpose(0, 2, 1, 3)
    s = sp(q) @ sp(k).transpose(0, 1, 3, 2) / np.sqrt(d)
    s = bias(s)
    w = np.exp(s - s.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    return (w @ sp(v)).transpose(0, 2, 1, 3).reshape(b, lq, e)

  fmin = np.finfo(np.float32).min
  length = x.shape[1]
  c = np.tril(np.ones((length, length)))
  pad = np.where(mask, 0.0, fmin)[:, None, None, :]
  ppad = np.where(pmask, 0.0, fmin)[:, None, None, :]
  x = f(x) + f(p["positions_embed"]["embedding"])[pos]
  prompt = f(prompt)
  e = x.shape[-1]
  for i in range(len([k for k in p if k.startswith("h_")])):
    xa, sa = p[f"xattns_{i}"], p[f"h_{i}"]
    kv = prompt @ f(xa["key_value"]["kernel"])
    q = ln(x, xa["layernorm"]) @ f(xa["query"]["kernel"])
    a = mha(q, kv[..., :e], kv[..., e:], lambda s: s + ppad) @ f(xa["attention_out"]["kernel"]) + x
    x = a + (gelu(ln(a, xa["ln"]) @ f(xa["linear1"]["kernel"])) *
             (a @ f(xa["gated_layer"]["kernel"]))) @ f(xa["linear2"]["kernel"])
    dense = lambda v, q: v @ f(q["kernel"]) + f(q["bias"])
    qkv = dense(x, sa["c_attn"])
    att = mha(qkv[..., :e], qkv[..., e:2 * e], qkv[..., 2 * e:],
              lambda s: s * c - 1e4 * (1 - c) + pad)
    n = ln(x + dense(att, sa["c_proj"]), sa["ln_1"])
    g = gelu(dense(n, sa["c_fc"])) * (n @ f(sa["gated_layer"]["kernel"]))
    x = ln(n + dense(g, sa["mlp_proj"]), sa["ln_2"])
  return x


def test_controller_matches_spec_transcription():
  e, heads, length, lp = 16, 2, 7, 5
  mod = controller.XAttnGPT(e, 2, heads, heads)
  rng = np.random.default_rng(4)
  x = jnp.asarray(rng.normal(size=(2, length, e)), jnp.float32)
  prompt = jnp.asarray(rng.normal(size=(2, lp, e)), jnp.float32)
  mask = jnp.asarray(rng.random((2, length)) > 0.3).at[:, 0].set(True)
  pmask = jnp.asarray(rng.random((2, lp)) > 0.3).at[:, 0].set(True)
  pos = jnp.asarray(rng.integers(0, 10, (2, length)))
  params = mod.init(jax.random.key(0), x, mask, pos, prompt, pmask)["params"]
  # Perturb LayerNorm parameters so that their placement matters.
  params = jax.tree.map(lambda a: a + 0.1 * jax.random.normal(jax.random.key(1), a.shape), params)
  out = mod.apply({"params": params}, x, mask, pos, prompt, pmask)
  ref = _ref_xattn_gpt(jax.tree.map(np.asarray, params), x, np.asarray(mask), np.asarray(pos),
                       prompt, np.asarray(pmask), heads)
  np.testing.assert_allclose(np.asarray(out), ref, atol=2e-4)


# ----------------------------------------------------------------------------- VIMA
@pytest.fixture(scope="module")
def vima():
  cfg = sizes.get_config("vima", "2M", **SMALL)
  model = VIMAPolicy(cfg, TinyLM())
  batch = make_batch()
  return model, fast_init(model, batch), batch, jax.jit(model.apply)


def test_causality(vima):
  model, params, batch, apply = vima
  base = apply(params, batch)
  t = 1
  other = make_batch(seed=7)
  later = lambda x, y: x.at[:, t + 1:].set(y[:, t + 1:])
  obs = jax.tree.map(later, batch.obs, other.obs)
  acts = batch.actions.at[:, t:].set(other.actions[:, t:])  # a_t is read only after step t
  changed = apply(params, dataclasses.replace(batch, obs=obs, actions=acts,
                                              ee=later(batch.ee, other.ee)))
  for a, b in zip(base, changed):
    np.testing.assert_allclose(np.asarray(a[:, :t + 1]), np.asarray(b[:, :t + 1]), atol=1e-5)
    assert np.abs(np.asarray(a[:, t + 1:]) - np.asarray(b[:, t + 1:])).max() > 1e-4


def test_padding_does_not_change_outputs(vima):
  model, params, batch, apply = vima
  base = apply(params, batch)
  pr = batch.prompt
  extra = lambda x: jnp.concatenate([x, jnp.zeros((B, 3), x.dtype)], 1)  # 3 padding items
  prompt = Prompt(extra(pr.item_type), extra(pr.word) + 0, extra(pr.image),
                  pad_objects(pr.images, 1))
  padded = dataclasses.replace(batch, prompt=prompt, obs=pad_objects(batch.obs, 2))
  cfg = dataclasses.replace(model.cfg, max_prompt_len=model.cfg.max_prompt_len + 8)
  out = jax.jit(VIMAPolicy(cfg, TinyLM()).apply)(params, padded)
  for a, b in zip(base, out):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-5)
  # Masked slots matter only through the mask: changing the mask of a real object does change.
  obs = dataclasses.replace(batch.obs, obj_mask=batch.obs.obj_mask.at[:, :, 0, 0].set(False))
  moved = apply(params, dataclasses.replace(batch, obs=obs))
  assert np.abs(np.asarray(moved[0]) - np.asarray(base[0])).max() > 1e-4


def test_kv_cache_matches_full_forward(vima):
  model, params, batch, apply = vima
  full = apply(params, batch)
  first = jax.tree.map(lambda x: x[:, 0], batch.obs)
  state = jax.jit(lambda p: model.apply(p, batch.prompt, first, T, method=VIMAPolicy.start))(params)
  step = jax.jit(lambda p, s, o, e, a: model.apply(p, s, o, e, a, method=VIMAPolicy.step))
  prev = jnp.zeros((B, 12), jnp.int32)
  for t in range(T):
    obs_t = jax.tree.map(lambda x: x[:, t], batch.obs)
    logits, state = step(params, state, obs_t, batch.ee[:, t], prev)
    prev = batch.actions[:, t]
    for a, b in zip(full, logits):
      np.testing.assert_allclose(np.asarray(a[:, t]), np.asarray(b), atol=1e-5)
  assert int(state["t"]) == T


# ----------------------------------------------------------------------------- baselines
@pytest.mark.slow  # 1.5-3 min of XLA compile each on the shared CPU (seconds once cached)
@pytest.mark.parametrize("name", ["gato", "flamingo", "gpt", "object_perceiver", "gpt_decoder"])
def test_baseline_forward_backward(name):
  cfg = sizes.get_config(name, "2M", **dict(SMALL, n_layers=1, perceiver_blocks=1))
  model = baselines.make_model(cfg, TinyLM())
  batch = make_batch(frames=True)
  params = fast_init(model, batch)

  def loss(p):
    logits = model.apply(p, batch, False, rngs={"dropout": jax.random.key(1)})
    return loss_fn(logits, batch)[0]

  value, grads = jax.jit(jax.value_and_grad(loss))(params)
  assert np.isfinite(float(value))
  leaves = jax.tree.leaves(grads)
  assert all(bool(jnp.isfinite(g).all()) for g in leaves)
  assert sum(float(jnp.abs(g).sum()) for g in leaves) > 0


def test_recompute_rollout_matches_forward():
  cfg = sizes.get_config("gpt_decoder", "2M", **dict(SMALL, n_layers=1))
  model = baselines.make_model(cfg, TinyLM())
  batch = make_batch()
  params = fast_init(model, batch)
  full = jax.jit(model.apply)(params, batch)
  first = jax.tree.map(lambda x: x[:, 0], batch.obs)
  state = model.apply(params, batch.prompt, first, T, method="start")
  step = jax.jit(lambda p, s, o, e, a: model.apply(p, s, o, e, a, method="step"))
  prev = jnp.zeros((B, 12), jnp.int32)
  for t in range(T):
    logits, state = step(params, state, jax.tree.map(lambda x: x[:, t], batch.obs),
                         batch.ee[:, t], prev)
    prev = batch.actions[:, t]
    for a, b in zip(full, logits):
      np.testing.assert_allclose(np.asarray(a[:, t]), np.asarray(b), atol=1e-5)


def test_vit_last_block_class_token_only_is_exact():
  """pool="cls": the last block computes only the class token (its query over all keys, its MLP);
  same parameters and the same output as running the block on every token and taking token 0."""
  from models.obj_encoder import ViT
  x = jax.random.normal(jax.random.key(0), (6, 32, 32, 3))
  fast, full = ViT(64, 3, 4, out_dim=48), ViT(64, 3, 4, out_dim=48, cls_only_last=False)
  params = fast.init(jax.random.key(1), x)
  assert jax.tree.structure(params) == jax.tree.structure(full.init(jax.random.key(1), x))
  y, ref = fast.apply(params, x), full.apply(params, x)
  assert y.shape == (6, 48)
  np.testing.assert_allclose(np.asarray(y), np.asarray(ref), atol=2e-6, rtol=0)
  # the saved work: the last block's MLP and attention output run on 1 of 5 tokens
  flops = lambda m: jax.jit(lambda p: m.apply(p, x)).lower(params).compile().cost_analysis()
  cost = [flops(m) for m in (fast, full)]
  cost = [c[0] if isinstance(c, list) else c for c in cost]
  assert cost[0]["flops"] < 0.9 * cost[1]["flops"]
