"""Behaviour-cloning training tests (CPU, tiny): configs, optimiser, data order, augmentation
statistics, overfitting 8 episodes, and bitwise resume.

Model used for the training tests: the real 2M controller (E=256, 1 block, 8+8 heads) and real
action heads, with CPU stand-ins for the big encoders: a random 2-layer 32-wide BERT instead of
MiniLM (`lm.tiny`, same tokenizer) and a 1-layer 32-wide crop ViT / bbox MLP instead of 768x4.
Every training run here and in tests/test_train_budget.py uses one recipe (`RECIPE`, in
tests/train_fixtures.py), so they compile one train step between them.
"""
from __future__ import annotations

import jax
import numpy as np
import optax
import pytest

# Before the CPU client starts: synchronous dispatch (see train_lib on the jaxlib 0.10 CPU hang).
jax.config.update("jax_cpu_enable_async_dispatch", False)

from train import input_pipeline as ip
from train import optim
from train.configs import base, small
import tiny_train  # tests/tiny_train.py
from train_fixtures import RECIPE

TASKS = "visual_manipulation,rotate,novel_noun,scene_understanding"  # <= 3 steps: one t bucket



@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  from vimajax.gen import generate
  root = tmp_path_factory.mktemp("bcdata") / "ds8"
  generate(root, tasks=TASKS, episodes_per_task=2, source="synthetic", progress=False,
           shard_size=8, log=lambda *_: None)
  return str(root)


# RECIPE (train_fixtures): the overfit recipe, dropout 0.05 included.
OVERFIT_STEPS = 100


def tiny_config(dataset, **kw):
  defaults = dict(val_dataset=dataset, log_every=10, **RECIPE)
  return tiny_train.tiny_config(dataset, **{**defaults, **kw})


# ----------------------------------------------------------------------------- configs
def test_every_config_builds_a_model_config():
  import models
  from train import bc
  names = bc.config_names()
  for want in ("small", "vima_4m", "vima_9m", "vima_20m", "vima_43m", "vima_92m", "vima_200m",
               "gato", "flamingo", "gpt", "object_perceiver", "gpt_decoder"):
    assert want in names
  import importlib
  for n in names:
    mod = importlib.import_module(f"train.configs.{n}")
    assert "python -m train.bc --config" in mod.__doc__ and "Expect" in mod.__doc__
    c = mod.get_config()
    mc = models.get_config(**c.model.to_dict())
    assert mc.dtype == "bfloat16" and c.batch_size == 128 and c.lr == 1e-4
  assert importlib.import_module("train.configs.vima_200m").get_config().model.embed_dim == 768
  with pytest.raises(ValueError, match="valid"):
    importlib.import_module("train.configs.gato").get_config("3M")


def test_overrides_and_unknown_field_error():
  c = base.override(small.get_config(), {"lr": 3e-4, "model.dropout": 0.0, "aug.probs": (1.0,)})
  assert c.lr == 3e-4 and c.model.dropout == 0.0 and c.aug.probs == (1.0,)
  assert small.get_config().lr == 1e-4  # the original is untouched
  with pytest.raises(ValueError, match=r"unknown config field 'lrr'.*'lr'"):
    base.override(small.get_config(), {"lrr": 1.0})
  with pytest.raises(ValueError, match=r"model.*'dropout'"):
    base.override(small.get_config(), {"model.drop": 1.0})


def test_command_line_overrides(tmp_path):
  from absl import flags
  from ml_collections import config_flags
  from train import bc
  argv = bc.resolve_config_arg(["prog", "--config", "small", "--config.lr=0.5",
                                "--config.model.dropout=0.0"])
  fv = flags.FlagValues()
  config_flags.DEFINE_config_file("config", None, "", flag_values=fv, lock_config=True,
                                  sys_argv=argv)
  fv(argv)
  assert fv.config.lr == 0.5 and fv.config.model.dropout == 0.0 and fv.config.batch_size == 128
  fv2 = flags.FlagValues()
  bad = bc.resolve_config_arg(["prog", "--config", "small", "--config.no_such_field=1"])
  with pytest.raises(Exception, match="no_such_field"):
    config_flags.DEFINE_config_file("config", None, "", flag_values=fv2, lock_config=True,
                                    sys_argv=bad)
    fv2(bad)
  with pytest.raises(SystemExit, match=r"unknown config field 'no_such_field'.*'lr'"):
    bc.check_overrides(bad)
  bc.check_overrides(argv)  # known fields pass
  with pytest.raises(SystemExit, match="valid: .*small"):
    bc.resolve_config_arg(["prog", "--config", "nonexistent"])


# ----------------------------------------------------------------------------- optimiser
def test_schedule_warmup_then_cosine():
  c = small.get_config()
  s = optim.lr_schedule(c)
  assert float(s(0)) == 0.0
  assert float(s(3500)) == pytest.approx(0.5e-4, rel=1e-5)
  assert float(s(7000)) == pytest.approx(1e-4, rel=1e-5)
  assert float(s(7000 + 8500)) == pytest.approx(0.5e-4, rel=1e-3)
  assert float(s(24000)) == pytest.approx(0.0, abs=1e-9)


def test_optimizer_freezes_lm_and_decays_layers():
  import jax.numpy as jnp
  c = base.override(small.get_config(), {"lm.layer_decay": 0.5, "grad_clip": 0.0,
                                         "warmup_steps": 0})
  ones = lambda: {"kernel": jnp.ones((3, 3))}
  params = {"lm": {"embeddings": ones(), "layer_0": ones(), "layer_1": ones(), "layer_2": ones()},
            "head": ones()}
  tx, _ = optim.make_optimizer(params, c)
  grads = jax_tree_full(params, 0.7)
  upd, _ = tx.update(grads, tx.init(params), params)
  mag = {k: float(jnp.abs(v["kernel"]).mean()) for k, v in upd["lm"].items()}
  head = float(jnp.abs(upd["head"]["kernel"]).mean())
  assert mag["embeddings"] == 0.0 and mag["layer_0"] == 0.0  # frozen (only the last 2 train)
  assert head > 0 and mag["layer_2"] == pytest.approx(0.5 * head, rel=1e-4)  # decay^(3-2)
  assert mag["layer_1"] == pytest.approx(0.25 * head, rel=1e-4)  # decay^(3-1)
  trainable, frozen = optim.trainable_count(params, c)
  assert (trainable, frozen) == (27, 18)


def jax_tree_full(tree, value):
  import jax
  import jax.numpy as jnp
  return jax.tree.map(lambda x: jnp.full_like(x, value), tree)


def test_clip_counts_trainable_grads_only():
  import jax.numpy as jnp
  c = small.get_config()
  params = {"lm": {"embeddings": {"w": jnp.zeros(4)}, "layer_0": {"w": jnp.zeros(1)},
                   "layer_1": {"w": jnp.zeros(1)}}, "head": {"w": jnp.zeros(2)}}
  pre = optim.grad_preprocess(optim.param_labels(params, c), 1.0)
  grads = {"lm": {"embeddings": {"w": jnp.full(4, 1e6)}, "layer_0": {"w": jnp.full(1, 0.3)},
                  "layer_1": {"w": jnp.full(1, 0.4)}}, "head": {"w": jnp.full(2, 0.1)}}
  out, _ = pre.update(grads, pre.init(params), params)
  assert float(jnp.abs(out["lm"]["embeddings"]["w"]).max()) == 0.0  # frozen: zeroed, not counted
  np.testing.assert_allclose(out["head"]["w"], 0.1, rtol=1e-6)  # trainable norm 0.52 < 1: kept
  big = jax_tree_full(grads, 3.0)
  out, _ = pre.update(big, pre.init(params), params)
  norm = float(optax.global_norm(out))
  assert norm == pytest.approx(1.0, rel=1e-5)  # clipped to 1 over the 5 trainable entries


# ----------------------------------------------------------------------------- data order
def test_batch_plan_is_a_function_of_seed_and_step():
  lengths = np.array([1, 3, 2, 3, 1, 2, 3, 1, 2, 2, 1, 3])
  ids = np.arange(100, 112)
  a = ip.BatchPlan(ids, lengths, 4, 3, seed=7)
  b = ip.BatchPlan(ids, lengths, 4, 3, seed=7)
  assert a.per_epoch == 3
  for s in (5, 0, 3, 7):  # any order of queries
    np.testing.assert_array_equal(a.batch(s), b.batch(s))
  epoch = np.concatenate([a.batch(s) for s in range(3)])
  assert sorted(epoch) == list(ids)  # one epoch = every episode once
  spread = [np.ptp(lengths[a.batch(s) - 100]) for s in range(3)]
  assert max(spread) <= 1  # bucketing: batches of similar length
  assert not np.array_equal(a.batch(0), ip.BatchPlan(ids, lengths, 4, 3, seed=8).batch(0)) or \
      not np.array_equal(a.batch(1), ip.BatchPlan(ids, lengths, 4, 3, seed=8).batch(1))
  small_plan = ip.BatchPlan(np.arange(3), np.ones(3), 8, 1, 0)  # fewer episodes than a batch
  assert len(small_plan.batch(0)) == 8 and set(small_plan.batch(0)) == {0, 1, 2}


def test_split_is_disjoint_and_stable():
  tr, va = ip.split_indices(100, 0.05)
  assert len(va) == 5 and not set(tr) & set(va) and len(tr) + len(va) == 100
  np.testing.assert_array_equal(va, ip.split_indices(100, 0.05)[1])
  with pytest.raises(ValueError, match="val_fraction"):
    ip.split_indices(10, 1.5)


def test_pipeline_batches_and_resumed_order(dataset):
  import models
  c = tiny_config(dataset)
  spec = ip.make_spec(c, models.get_config(**c.model.to_dict()))
  ids = np.arange(8)
  full = [(b, i) for b, i in ip.train_batches(dataset, ids, spec, 0, 4)]
  later = [(b, i) for b, i in ip.train_batches(dataset, ids, spec, 2, 4)]
  for (b1, i1), (b2, i2) in zip(full[2:], later):
    assert i1["step"] == i2["step"]
    np.testing.assert_array_equal(i1["ids"], i2["ids"])
    np.testing.assert_array_equal(b1.obs.crops, b2.obs.crops)  # augmentation replays too
  b, info = full[0]
  t = info["t_pad"]
  assert t == 3 and b.obs.crops.shape == (8, t, 2, 9, 3, 32, 32) and b.actions.shape == (8, t, 12)
  assert b.prompt.images.crops.shape == (8, 8, 2, 8, 3, 32, 32)
  assert sorted(info["ids"]) == list(range(8))  # batch 8 = the whole set, in a seeded order
  n = b.step_mask.sum(1)
  assert (n >= 1).all() and not b.obs.obj_mask[~b.step_mask].any()  # padded steps carry nothing
  assert (b.prompt.item_type == 2).any() and (b.prompt.item_type == 1).any()
  # labels are the stored bins of the episode
  from vimajax.data import open_dataset
  ep = open_dataset(dataset).episode(int(info["ids"][0]))
  np.testing.assert_array_equal(b.actions[0, :len(ep["action_bins"])], ep["action_bins"])


def test_batch_maker_first_calls_from_many_threads(dataset):
  """grain's reader threads make a fresh BatchMaker's first batches at once: each must see the
  dataset and the tokenizer (the dataset used to be set before the tokenizer was loaded)."""
  import concurrent.futures

  import models
  c = tiny_config(dataset)
  spec = ip.make_spec(c, models.get_config(**c.model.to_dict()))
  plan = ip.BatchPlan(np.arange(8), ip.lengths_of(dataset)[:8], spec.batch_size, spec.bucket_window,
                      spec.seed)
  for _ in range(3):
    maker = ip.BatchMaker(dataset, plan, spec, True)
    with concurrent.futures.ThreadPoolExecutor(8) as pool:
      infos = [info for _, info in pool.map(maker, range(8))]
    assert [i["step"] for i in infos] == list(range(8))


# ----------------------------------------------------------------------------- augmentation
def test_close_batches_stops_workers_with_batches_in_flight(dataset):
  """A halted run's iterator (workers still making batches) closes at once, all workers gone."""
  import multiprocessing

  import models
  from absl import flags as absl_flags
  if not absl_flags.FLAGS.is_parsed():  # grain's worker processes read absl flags
    absl_flags.FLAGS.mark_as_parsed()
  c = tiny_config(dataset)
  spec = ip.make_spec(c, models.get_config(**c.model.to_dict()))
  it = ip.train_batches(dataset, np.arange(8), spec, 0, 50, num_workers=2, num_threads=1,
                        prefetch=2)
  b, info = next(it)
  assert info["step"] == 0 and b.actions.shape[0] == 8
  assert ip.close_batches(it) == 2
  assert not [p for p in multiprocessing.active_children() if p.name.startswith("grain-")]
  assert ip.close_batches(iter([])) == 0  # nothing to stop: a plain iterator


def test_augmentation_statistics(dataset):
  import models
  from vimajax.data import open_dataset
  c = tiny_config(dataset)
  spec = ip.make_spec(c, models.get_config(**c.model.to_dict()))
  ds = open_dataset(dataset)
  ep = ds.episode(0, fields=list(ip.BASE_FIELDS + ip.OBJECT_FIELDS + ("rgb",)), trim=False,
                  decode=False)
  tok = ip.tokenizer_for("minilm")
  T = int(ep["num_steps"])
  base_arr = ip.episode_arrays(ep, 4, spec, tok)
  trials, hits, total_added = 0, 0, 0
  for k in range(1500):
    arr = {key: v.copy() for key, v in base_arr.items()}
    added = ip.augment(arr, T, np.random.default_rng([3, k]), spec, lambda: ep["rgb"])
    per_step = arr["obs_mask"].sum((1, 2)) - base_arr["obs_mask"].sum((1, 2))
    assert per_step.sum() == added and per_step.max() <= 1 and per_step[T:].sum() == 0
    trials += T
    hits += int((per_step > 0).sum())
    total_added += added
    if added:  # the extra slot is a real crop with a box inside the image
      t, v, s = np.argwhere(arr["obs_mask"] & ~base_arr["obs_mask"])[0]
      x, y, h, w = arr["obs_bbox"][t, v, s]
      assert 0 <= x < 256 and 0 <= y < 128 and 7 <= h <= 63 and 7 <= w <= 63
      assert arr["obs_crops"][t, v, s].shape == (3, 32, 32)
  p = hits / trials
  sigma = np.sqrt(0.05 * 0.95 / trials)
  assert abs(p - 0.05) < 4 * sigma, (p, trials)
  off = base.override(c, {"aug.probs": (1.0,)})
  spec0 = ip.make_spec(off, models.get_config(**off.model.to_dict()))
  arr = {key: v.copy() for key, v in base_arr.items()}
  assert ip.augment(arr, T, np.random.default_rng(0), spec0, lambda: ep["rgb"]) == 0
  with pytest.raises(ValueError, match="distribution"):
    ip.make_spec(base.override(c, {"aug.probs": (0.5, 0.6)}), models.get_config())


# ----------------------------------------------------------------------------- training
@pytest.fixture(scope="module")
def overfit_run(dataset, tmp_path_factory):
  from train import train_lib
  wd = tmp_path_factory.mktemp("overfit")
  # Augmentation off (no random extra objects); one evaluation, after the last step.
  c = tiny_config(dataset, num_train_steps=OVERFIT_STEPS, eval_every=OVERFIT_STEPS,
                  **{"aug.probs": (1.0,)})
  return train_lib.train_and_evaluate(c, wd, log=lambda *_: None), wd


def test_overfit_eight_episodes(overfit_run):
  summary, wd = overfit_run
  assert summary["step"] == OVERFIT_STEPS
  acc = summary["final_eval"]["acc/mean"]  # the same 8 episodes, no augmentation
  assert acc >= 0.95, summary["final_eval"]  # within OVERFIT_STEPS steps
  assert summary["best_val_acc"] == pytest.approx(acc)
  for f in ("train.csv", "eval.csv", "curves.png", "summary.json", "config.json"):
    assert (wd / f).exists(), f
  assert any((wd / "tb").iterdir())
  import csv
  rows = list(csv.DictReader((wd / "train.csv").open()))
  for col in ("loss", "acc/mean", "ce/pose0_position_x", "lr", "samples_per_s", "input_headroom"):
    assert col in rows[0]
  assert float(rows[-1]["loss"]) < float(rows[0]["loss"])
  assert (wd / "checkpoints" / "best").exists() and (wd / "checkpoints" / "latest").exists()


def test_resume_matches_uninterrupted(dataset, tmp_path):
  import jax
  from train import train_lib
  quiet = lambda *_: None
  # RECIPE has dropout on (0.05): a resumed run must also replay the dropout keys.
  c = tiny_config(dataset, num_train_steps=4, checkpoint_every=2, eval_every=100)
  assert c.model.dropout > 0
  full = train_lib.train_and_evaluate(c, tmp_path / "full", log=quiet)
  part = train_lib.train_and_evaluate(base.override(c, {"halt_after_steps": 2}), tmp_path / "cut",
                                      log=quiet)
  assert part["step"] == 2
  logs = []
  rest = train_lib.train_and_evaluate(c, tmp_path / "cut", log=logs.append)
  assert any("resumed" in m and "step 2" in m for m in logs)
  assert rest["step"] == 4
  a = jax.tree.leaves(full["state"].params)
  b = jax.tree.leaves(rest["state"].params)
  worst = max(float(np.abs(np.asarray(x) - np.asarray(y)).max()) for x, y in zip(a, b))
  assert worst <= 1e-6, worst
  moved = max(float(np.abs(np.asarray(x) - np.asarray(y)).max())
              for x, y in zip(a, jax.tree.leaves(part["state"].params)))
  assert moved > 0  # the last two steps did change the parameters


def test_distributed_initialize_on_one_host():
  """config.distributed.enabled on one host: jax.distributed.initialize with 1 process, then a
  sharded computation over the mesh (in a subprocess: initialize is once per process)."""
  import socket
  import subprocess
  import sys
  with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
  code = f"""
import jax, jax.numpy as jnp, numpy as np
from train.configs import base, small
from train import train_lib
c = base.override(small.get_config(), {{"distributed.enabled": True,
    "distributed.coordinator_address": "127.0.0.1:{port}", "distributed.num_processes": 1,
    "distributed.process_id": 0}})
train_lib.init_distributed(c)
assert jax.distributed.is_initialized() and jax.process_count() == 1
from jax.sharding import NamedSharding, PartitionSpec as P
mesh = train_lib.make_mesh()
x = train_lib.to_global({{"a": np.arange(8.0)}}, NamedSharding(mesh, P("data")))
print("OK", float(jax.jit(lambda t: t["a"].sum())(x)))
"""
  out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=240,
                       env={**__import__("os").environ, "JAX_PLATFORMS": "cpu"})
  assert out.returncode == 0 and "OK 28.0" in out.stdout, out.stderr[-2000:]
