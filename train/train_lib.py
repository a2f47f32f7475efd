"""Behaviour-cloning training (spec §9): `train_and_evaluate(config, workdir)` and the pure steps.

`train_step(state, batch, key, model, tx)` and `eval_step(params, batch, model)` are top-level pure
functions (flax examples/wmt style); `train_and_evaluate` wires data, model, optimiser, sharding,
checkpoints and logs around them:
* bf16 compute (`config.model.dtype`), fp32 parameters and optimiser state;
* data-parallel over every device of every process: a 1-D `Mesh` ("data"), the batch sharded on its
  leading axis, the state replicated; `jax.distributed.initialize` when `config.distributed.enabled`;
* the dropout key of step s is fold_in(fold_in(key(seed, impl), 2), s) with impl =
  `config.prng_impl` (`train.prng.PRNG_IMPLS`; the parameters always come from the default
  threefry key(seed)), and the data of step s is a function of (seed, s): nothing random is stored
  in a checkpoint, so a resumed run reproduces an uninterrupted one.
"""
from __future__ import annotations

import functools
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

import models
from models import language
from train import checkpoints, input_pipeline, optim
from train.param_init import fast_init
from train.configs import base
from train.prng import PRNG_IMPLS, check_prng_impl, prng_key  # noqa: F401 (re-exported)
from train.metrics_writer import MetricsWriter


def dropout_key(config):
  """The run's dropout key (train_step folds in the step): a function of (seed, prng_impl) only."""
  return jax.random.fold_in(prng_key(config.seed, config.get("prng_impl", "threefry")), 2)


@struct.dataclass
class TrainState:
  step: jax.Array  # int32 []
  params: dict  # float32 master weights
  opt_state: optax.OptState


def train_step(state: TrainState, batch: models.Batch, key, model, tx, deterministic=False):
  """One optimiser step -> (new state, metrics). key: the run's dropout key (folded with step);
  deterministic=True (benchmarks only) trains without dropout and ignores the key."""
  dkey = jax.random.fold_in(key, state.step)

  def loss(params):
    logits = model.apply({"params": params}, batch, deterministic=deterministic,
                         rngs={"dropout": dkey})
    return models.loss_fn(logits, batch)

  (_, metrics), grads = jax.value_and_grad(loss, has_aux=True)(state.params)
  updates, opt_state = tx.update(grads, state.opt_state, state.params)
  params = optax.apply_updates(state.params, updates)
  metrics["update_norm"] = optax.global_norm(updates)
  return TrainState(state.step + 1, params, opt_state), metrics


def eval_step(params, batch: models.Batch, model):
  """Deterministic forward -> metrics weighted by the batch's valid steps (sum later / n)."""
  logits = model.apply({"params": params}, batch, deterministic=True)
  _, metrics = models.loss_fn(logits, batch)
  n = batch.step_mask.sum().astype(jnp.float32)
  return {k: v * n for k, v in metrics.items()} | {"n": n}


# ----------------------------------------------------------------------------- setup helpers
def init_distributed(config) -> None:
  d = config.distributed
  if not d.enabled:
    return
  kw = {}
  if d.coordinator_address:
    kw["coordinator_address"] = d.coordinator_address
  if d.num_processes > 0:
    kw["num_processes"] = d.num_processes
  if d.process_id >= 0:
    kw["process_id"] = d.process_id
  if not jax.distributed.is_initialized():
    jax.distributed.initialize(**kw)


def resolve_dataset(config, log=print) -> str:
  """The dataset dir; with config.dataset == "" the default is generated when missing."""
  from vimajax.data import store
  path = config.dataset or base.DEFAULT_DATASET
  manifest = Path(path) / store.MANIFEST
  complete = manifest.exists() and store.read_manifest(path)["complete"]
  if not complete and manifest.exists() and config.get("allow_incomplete_dataset", False):
    n = sum(s["num_episodes"] for s in store.read_manifest(path)["shards"])
    if not n:
      raise FileNotFoundError(f"dataset {path} has no committed shard yet")
    log(f"train: NOTE {path} is incomplete; training on its {n} committed episodes")
    complete = True
  if not complete:
    if config.dataset:
      raise FileNotFoundError(f"dataset {path} not found or incomplete (write it with python -m vimajax.gen)")
    if jax.process_index() == 0:
      from vimajax.gen import generate
      log(f"train: default dataset {path} missing; generating it (vimajax.gen.generate)")
      generate(path, episodes_per_task=config.gen.episodes_per_task, source=config.gen.source,
               num_envs=config.gen.num_envs, log=log)
    multihost_utils.sync_global_devices("dataset")
  if store.read_manifest(path)["identity"]["source"] == "synthetic":
    log(f"train: NOTE {path} was made by the SYNTHETIC test source (fake episodes, not simulated)")
  return path


def build_model(config):
  """-> (ModelConfig, policy module, pretrained LM params or None)."""
  mc = models.get_config(**config.model.to_dict())
  if config.lm.tiny:  # CPU-test stand-in with the minilm tokenizer's vocabulary
    from models.bert import BertConfig, BertEncoder
    if config.lm.name != "minilm":
      raise ValueError("lm.tiny uses the minilm tokenizer; set lm.name='minilm'")
    lm, lm_params = BertEncoder(BertConfig(hidden_size=32, num_hidden_layers=2,
                                           num_attention_heads=2, intermediate_size=64)), None
  elif config.lm.get("random_init", False):  # same architecture, random weights (init draws them)
    lm, lm_params = language.language_model_module(config.lm.name, config.lm.path or None,
                                                   mc.compute_dtype), None
  else:
    lm, lm_params, _ = language.load_language_model(config.lm.name, config.lm.path or None,
                                                    mc.compute_dtype)
  return mc, models.make_model(mc, language.with_attention(lm, mc.attention)), lm_params


def make_mesh() -> Mesh:
  return Mesh(np.asarray(jax.devices()), ("data",))


def to_global(batch, sharding):
  """Process-local numpy batch -> global jax arrays sharded on the batch axis."""
  return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, x), batch)


def init_state(config, model, tx_fn, lm_params, example, repl):
  """-> (TrainState at step 0, optimiser, lr schedule, dropout key: `dropout_key(config)`)."""
  dkey = dropout_key(config)  # first: a bad prng_impl fails before the init
  key = jax.random.key(config.seed, impl=PRNG_IMPLS["threefry"])
  k = jax.random.fold_in(key, 1)
  params = fast_init(model, {"params": k, "dropout": k}, example, out_shardings=repl,
                     deterministic=True)["params"]
  params = jax.tree.map(lambda p: p.astype(jnp.float32), params)
  if lm_params is not None:
    want = jax.tree.map(jnp.shape, params["lm"])
    if jax.tree.map(jnp.shape, lm_params) != want:
      raise ValueError("pretrained LM params do not match the model's lm subtree")
    params = dict(params, lm=jax.device_put(jax.tree.map(lambda p: jnp.asarray(p, jnp.float32),
                                                         lm_params), repl))
  tx, schedule = tx_fn(params)
  step0 = jax.device_put(jnp.zeros((), jnp.int32), repl)  # as train_step returns it: no 2nd compile
  state = TrainState(step0, params, jax.jit(tx.init, out_shardings=repl)(params))
  return state, tx, schedule, dkey


# ----------------------------------------------------------------------------- main loop
def train_and_evaluate(config, workdir: str | Path, log=print) -> dict:
  """Trains config.num_train_steps steps in `workdir` (resuming from its latest checkpoint);
  returns a summary dict (also written to <workdir>/summary.json)."""
  t_run = time.perf_counter()
  check_prng_impl(config.get("prng_impl", "threefry"))  # fail before any data or model work
  init_distributed(config)
  if os.environ.get("JAX_PLATFORMS", "") == "cpu":
    # jaxlib 0.10 CPU sometimes never finishes an execution (every XLA worker idle in
    # block_until_ready; shared/notes/stack-probe.md, seen here at batch 8). Synchronous dispatch
    # (effective only before the CPU client starts) and small CPU batches avoid it so far.
    jax.config.update("jax_cpu_enable_async_dispatch", False)
  workdir = Path(workdir)
  lead = jax.process_index() == 0
  root = resolve_dataset(config, log)
  mc, model, lm_params = build_model(config)
  spec = input_pipeline.make_spec(config, mc)
  n_dev, n_proc = jax.device_count(), jax.process_count()
  if config.batch_size % n_dev:
    raise ValueError(f"batch_size {config.batch_size} not divisible by {n_dev} devices")
  n_eps = len(input_pipeline.lengths_of(root, spec.allow_incomplete))
  if config.val_dataset:
    train_ids, val_ids, val_root = np.arange(n_eps), None, config.val_dataset
    val_ids = np.arange(len(input_pipeline.lengths_of(val_root, spec.allow_incomplete)))
  else:
    train_ids, val_ids = input_pipeline.split_indices(n_eps, config.val_fraction)
    val_root = root
  mesh = make_mesh()
  repl, data_sh = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
  pk = dict(process_index=jax.process_index(), process_count=n_proc)

  def batches(start):
    return input_pipeline.train_batches(root, train_ids, spec, start, config.num_train_steps,
                                        config.num_workers, config.num_threads, config.prefetch, **pk)

  example, _ = next(input_pipeline.train_batches(root, train_ids, spec, 0, 1, 0, 1, 1, **pk))
  state, tx, schedule, dkey = init_state(config, model, lambda p: optim.make_optimizer(p, config),
                                         lm_params, to_global(example, data_sh), repl)
  n_train, n_frozen = optim.trainable_count(state.params, config)
  ckpt = checkpoints.Checkpointer(workdir, config.keep_best and len(val_ids) > 0)
  restored = ckpt.restore_latest(state)
  start = 0
  if restored is not None:
    state, start = restored
    log(f"train: resumed from {workdir}/checkpoints/latest at step {start}")
  if lead:
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "config.json").write_text(config.to_json(indent=2))
  log(f"train: {mc.model} {mc.size}, {n_train / 1e6:.2f}M trainable + {n_frozen / 1e6:.2f}M frozen "
      f"params, {len(train_ids)} train / {len(val_ids)} val episodes, batch {config.batch_size} on "
      f"{n_dev} device(s) x {n_proc} process(es), steps {start}..{config.num_train_steps}")

  step_fn = jax.jit(functools.partial(train_step, model=model, tx=tx),
                    in_shardings=(repl, data_sh, repl), out_shardings=(repl, repl),
                    donate_argnums=(0,))
  eval_fn = jax.jit(functools.partial(eval_step, model=model), in_shardings=(repl, data_sh),
                    out_shardings=repl)
  writer = MetricsWriter(workdir, lead)

  def evaluate(step):
    if not len(val_ids):
      return None
    tot = None
    for b, _ in input_pipeline.eval_batches(val_root, val_ids, spec, config.eval_batches,
                                            config.num_threads, **pk):
      m = eval_fn(state.params, to_global(b, data_sh))
      tot = m if tot is None else jax.tree.map(jnp.add, tot, m)
    tot = jax.device_get(tot)
    n = max(float(tot.pop("n")), 1.0)
    res = {k: float(v) / n for k, v in tot.items()}
    writer.write("eval", step, res)
    return res

  from tqdm import tqdm
  bar = tqdm(total=config.num_train_steps, initial=start, disable=not (config.progress and lead),
             unit="step", dynamic_ncols=True)
  pending, t_wait, t_make, t_last, n_last = [], 0.0, 0.0, time.perf_counter(), 0
  last_eval, timing, step = None, {}, start
  it = batches(start)
  halt = config.halt_after_steps
  while step < config.num_train_steps:
    t0 = time.perf_counter()
    batch, info = next(it)
    t_wait += time.perf_counter() - t0
    t_make += info["make_s"]
    if info["step"] != step:
      raise RuntimeError(f"input pipeline out of order: got step {info['step']} at step {step}")
    state, metrics = step_fn(state, to_global(batch, data_sh), dkey)
    step += 1
    n_last += 1
    pending.append((step, metrics, info))
    if step % config.log_every == 0 or step == config.num_train_steps:
      jax.block_until_ready(state.step)
      dt = time.perf_counter() - t_last
      timing = {"step_s": (dt - t_wait) / n_last, "input_wait_s": t_wait / n_last,
                "batch_make_s": t_make / n_last, "samples_per_s": n_last * config.batch_size / dt}
      timing["input_headroom"] = timing["step_s"] * max(1, config.num_workers) / max(
          timing["batch_make_s"], 1e-9)
      for s, m, inf in pending[-1:]:
        row = {k: float(v) for k, v in jax.device_get(m).items()} | timing
        row |= {"lr": float(schedule(s - 1)), "t_pad": inf["t_pad"],
                "aug_objects_per_step": float(inf["n_aug"].sum()) / max(inf["valid_steps"], 1)}
        writer.write("train", s, row)
        bar.set_postfix(loss=f"{row['loss']:.3f}", acc=f"{row['acc/mean']:.3f}",
                        sps=f"{timing['samples_per_s']:.1f}")
      pending, t_wait, t_make, t_last, n_last = [], 0.0, 0.0, time.perf_counter(), 0
    bar.update(1)
    out_of_time = 0 < config.get("max_train_seconds", 0.0) < time.perf_counter() - t_run
    if n_proc > 1:  # every process stops at the same step
      out_of_time = bool(multihost_utils.process_allgather(np.asarray(out_of_time)).any())
    final = step == config.num_train_steps or step == halt or out_of_time
    if step % config.eval_every == 0 or final:
      last_eval = evaluate(step)
      if last_eval is not None and ckpt.maybe_save_best(step, state, last_eval["acc/mean"]):
        log(f"train: step {step} new best val acc {last_eval['acc/mean']:.4f}")
    if step % config.checkpoint_every == 0 or final:
      ckpt.save_latest(step, state)
    if step == halt:
      log(f"train: halting after step {step} (config.halt_after_steps)")
      break
    if out_of_time:
      log(f"train: stopping after step {step}: max_train_seconds={config.max_train_seconds:g} spent")
      break
  input_pipeline.close_batches(it)  # a halt or time stop leaves workers with batches in flight
  bar.close()
  ckpt.close()
  png = writer.plot()
  writer.close()
  summary = {"step": int(step), "wall_s": time.perf_counter() - t_run, "final_eval": last_eval, "best_val_acc": ckpt.best_value,
             "timing": timing, "workdir": str(workdir), "dataset": root,
             "trainable_params": n_train, "frozen_params": n_frozen, "curves": str(png),
             "device": jax.devices()[0].device_kind, "devices": n_dev}
  if lead:
    (workdir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))
  return summary | {"state": state}
