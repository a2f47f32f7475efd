"""param_init.fast_init: the same parameter tree, shapes, dtypes and per-leaf initializers as
model.init, with a number of compiled random subgraphs that does not grow with the model (the
cause of the ~107 s jitted init of the 200M policy on an H200: one inlined subgraph per leaf).

The comparison with model.init's own values (statistics per leaf) is `slow`: model.init op by op
takes ~70 s on the shared CPU even for a tiny policy (and jitted it may deadlock there)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import linen as nn
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from benchmarks import model as bm
from models import baselines, sizes
from train import param_init

SMALL = dict(bm.QUICK, dtype="bfloat16", max_prompt_len=64, embed_dim=128, bbox_hidden=64,
             action_hidden=64, head_hidden=128, vit_width=64, vit_output_dim=64)
KEY = jax.random.key(0)


def _model(size="2M", lm="tiny", **overrides):
  cfg = sizes.get_config("vima", size, **overrides)
  return baselines.make_model(cfg, bm.make_lm(lm, None, jnp.bfloat16)[0]), cfg


@pytest.fixture(scope="module")
def small():
  model, cfg = _model(**SMALL)
  batch = bm.make_batch(2, 2, 3, 8, 1, 2, cfg.frame_hw)
  rngs = {"params": KEY, "dropout": KEY}
  plan = param_init.init_plan(model, rngs, batch, deterministic=True)
  return model, batch, param_init.fast_init(model, rngs, batch, plan=plan, deterministic=True), plan


def test_same_tree_shapes_dtypes_as_model_init(small):
  model, batch, fast, _ = small
  ref = jax.eval_shape(lambda k: model.init({"params": k, "dropout": k}, batch, deterministic=True),
                       KEY)
  assert jax.tree.structure(ref) == jax.tree.structure(fast)
  for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(ref), jax.tree.leaves(fast)):
    assert (a.shape, a.dtype) == (b.shape, b.dtype), jax.tree_util.keystr(path)


def test_every_leaf_drawn_by_its_own_initializer(small):
  """Grouping merges only equal initializers: in every group whose members hold distinct
  initializer objects, the last member equals ITS recorded init_fn on its key."""
  _, _, fast, plan = small
  merged = [m for m in plan.groups if len({id(plan.calls[i][1]) for i in m}) > 1]
  assert merged  # e.g. nn.initializers.orthogonal(sqrt 2) built anew in every MLP layer
  for m in merged:
    path, fn, args, kwargs = plan.calls[m[-1]]
    want = fn(jax.random.fold_in(KEY, m[-1]), *args, **kwargs)
    got = fast["params"]
    for k in path:
      got = got[k]
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=1e-5,
                               err_msg="/".join(path))  # vmapped vs single QR: float noise


def test_leaves_independent(small):
  _, _, fast, _ = small
  seen = set()
  for path, b in jax.tree_util.tree_leaves_with_path(fast):
    b = np.asarray(b)
    if b.size > 8 and not np.all(b == b.flat[0]):
      assert b.tobytes() not in seen, f"{jax.tree_util.keystr(path)} repeats another leaf"
      seen.add(b.tobytes())
  assert len(seen) > 40


class _Tiny(nn.Module):
  @nn.compact
  def __call__(self, x):
    return nn.Dense(8, kernel_init=nn.initializers.orthogonal())(nn.Embed(5, 4)(x))


def test_deterministic_keyed_and_sharded():
  repl = NamedSharding(Mesh(np.asarray(jax.devices()), ("data",)), P())
  x = jnp.zeros((2,), jnp.int32)
  a = param_init.fast_init(_Tiny(), KEY, x)
  b = param_init.fast_init(_Tiny(), {"params": KEY}, x, out_shardings=repl)
  c = param_init.fast_init(_Tiny(), jax.random.key(1), x)
  for u, v, w in zip(jax.tree.leaves(a), jax.tree.leaves(b), jax.tree.leaves(c)):
    np.testing.assert_array_equal(np.asarray(u), np.asarray(v))
    assert v.sharding == repl
    assert not np.array_equal(np.asarray(u), np.asarray(w)) or not np.asarray(u).any()


def test_subgraphs_do_not_grow_with_size():
  """The cause metric: random subgraphs in the init program. model.init: one per leaf (306 for
  20M, 468 for 200M); fast_init: one per group, about the same for both sizes."""
  counts = {}
  for size in ("20M", "200M"):
    model, cfg = _model(size, "minilm-random", dtype="bfloat16", max_prompt_len=256)
    batch = bm.make_batch(1, 1, 9, 32, 2, 8, cfg.frame_hw, 30000)
    plan = param_init.init_plan(model, KEY, batch)
    txt = jax.jit(plan.draw_all).lower(KEY).as_text()
    counts[size] = (len(plan.calls), len(plan.groups), txt.count("call @threefry2x32"))
  (leaves20, groups20, tf20), (leaves200, groups200, tf200) = counts["20M"], counts["200M"]
  assert leaves200 > 1.4 * leaves20  # model.init's program does grow with the layers
  assert groups200 <= groups20 + 2 and groups200 < leaves200 / 5, counts
  assert tf200 <= tf20 + 4, counts


def test_rejects_non_param_collections():
  class WithState(nn.Module):
    @nn.compact
    def __call__(self, x):
      self.variable("batch_stats", "m", jnp.zeros, (3,))
      return nn.Dense(3)(x)

  with pytest.raises(ValueError, match="batch_stats"):
    param_init.fast_init(WithState(), KEY, jnp.ones((1, 3)))


@pytest.mark.slow  # model.init op by op: ~70 s on the shared CPU
def test_same_distribution_per_leaf_as_model_init(small):
  """Constant leaves (zeros/ones) equal; random leaves of >= 512 values: equal mean and std
  within ~5 sigma."""
  model, batch, fast, _ = small
  ref = model.init({"params": KEY, "dropout": KEY}, batch, deterministic=True)
  n_checked = 0
  for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(ref), jax.tree.leaves(fast)):
    a, b, name = np.asarray(a, np.float64), np.asarray(b, np.float64), jax.tree_util.keystr(path)
    if np.all(a == a.flat[0]):
      np.testing.assert_array_equal(a, b, err_msg=name)
      continue
    assert not np.all(b == b.flat[0]), name
    if a.size >= 512:
      sa, sb = a.std(), b.std()
      assert abs(sb / sa - 1) < 5 / np.sqrt(2 * a.size) + 0.02, (name, sa, sb)
      assert abs(a.mean() - b.mean()) < 5 * sa * np.sqrt(2 / a.size), (name, a.mean(), b.mean())
      n_checked += 1
  assert n_checked >= 20
