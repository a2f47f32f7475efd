"""Behaviour-cloning training (spec §9): `train_and_evaluate(config, workdir)` and the pure steps.

`train_step(state, batch, key, model, tx)` and `eval_step(params, batch, model)` are top-level pure
functions (flax examples/wmt style); `train_and_evaluate` wires data, model, optimiser, sharding,
checkpoints and logs around them:
* bf16 compute (`config.model.dtype`), fp32 parameters and optimiser state;
* data-parallel over every device of every process: a 1-D `Mesh` ("data"), the batch sharded on its
  leading axis, the state replicated; `jax.distributed.initialize` when `config.distributed.enabled`;
* the dropout key of step s is fold_in(key(seed), s) and the data of step s is a function of
  (seed, s), so a resumed run reproduces an uninterrupted one.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
import types
from pathlib import Path
from typing import NamedTuple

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
from train.configs import base
from train.metrics_writer import MetricsWriter


@struct.dataclass
class TrainState:
  step: jax.Array  # int32 []
  params: dict  # float32 master weights
  opt_state: optax.OptState


def train_step(state: TrainState, batch: models.Batch, key, model, tx):
  """One optimiser step -> (new state, metrics). key: the run's dropout key (folded with step)."""
  dkey = jax.random.fold_in(key, state.step)

  def loss(params):
    logits = model.apply({"params": params}, batch, deterministic=False, rngs={"dropout": dkey})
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
  return mc, models.make_model(mc, lm), lm_params


def make_mesh() -> Mesh:
  return Mesh(np.asarray(jax.devices()), ("data",))


def to_global(batch, sharding):
  """Process-local numpy batch -> global jax arrays sharded on the batch axis."""
  return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, x), batch)


# ----------------------------------------------------------------------------- parameter init
# A jitted `model.init` compiles one random-number subgraph (threefry bits, the uniform/normal
# transform, QR for orthogonal kernels) per parameter, ~470 for the 200M VIMA policy; XLA inlines
# them all (~100k HLO instructions, ~2000 fusions), so its compile took 50-70 s on the CPU and
# ~107 s on an H200, while tracing takes ~2 s and the forward pass is dead code. `fast_init` draws
# the same leaves with the same initializers, but every group of leaves sharing (initializer,
# arguments) is ONE vmapped call: ~85 groups for every VIMA size (stacked layers collapse).
def _frozen(v):
  """Hashable stand-in for an initializer's closure value / argument (equal -> same behaviour)."""
  from flax import linen as nn
  if isinstance(v, nn.Module):  # e.g. DenseGeneral's kernel_init_wrap closes over its module
    return ("module", type(v), tuple((f.name, _frozen(getattr(v, f.name)))
                                     for f in dataclasses.fields(v) if f.name not in ("parent", "name")))
  if isinstance(v, (types.FunctionType, functools.partial)) or callable(v) and not isinstance(v, type):
    return _init_signature(v)
  if isinstance(v, (tuple, list)):
    return (type(v), tuple(_frozen(x) for x in v))
  if isinstance(v, dict):
    return ("dict", tuple(sorted((k, _frozen(x)) for k, x in v.items())))
  if isinstance(v, np.ndarray):
    return ("ndarray", v.shape, str(v.dtype), v.tobytes())
  if isinstance(v, jax.Array):  # tracers included
    return ("id", id(v))
  return (type(v), repr(v))


def _init_signature(fn):
  """Code, closure cells and defaults of an initializer (functions recursively), so the closures
  one factory builds with equal arguments (nn.initializers.orthogonal(sqrt 2) in every MLP) match;
  any other callable by identity."""
  if isinstance(fn, types.FunctionType):
    cells = tuple(_frozen(c.cell_contents) for c in fn.__closure__ or ())
    return ("fn", fn.__code__, cells, _frozen(fn.__defaults__), _frozen(fn.__kwdefaults__))
  if isinstance(fn, functools.partial):
    return ("partial", _init_signature(fn.func), _frozen(fn.args), _frozen(fn.keywords))
  return ("id", id(fn))


def record_param_inits(model, key, example, **kw):
  """Traces `model.init(key, example, **kw)` abstractly (jax.eval_shape, no XLA) and records the
  initializer of every parameter -> (shapes of model.init's output, [(path, init_fn, args,
  kwargs)] sorted by path)."""
  from flax.core import scope as flax_scope
  calls, orig = [], flax_scope.Scope.param

  def param(self, name, init_fn, *args, unbox=True, **kwargs):
    if not self.has_variable("params", name) and self.is_mutable_collection("params"):
      calls.append((tuple(self.path) + (name,), init_fn, args, kwargs))
    return orig(self, name, init_fn, *args, unbox=unbox, **kwargs)

  flax_scope.Scope.param = param
  try:
    shapes = jax.eval_shape(lambda k, b: model.init(k, b, **kw), key, example)
  finally:
    flax_scope.Scope.param = orig
  return shapes, sorted(calls, key=lambda c: c[0])


class InitPlan(NamedTuple):
  """What `fast_init` draws: calls [(path, init_fn, args, kwargs)] sorted by path, groups (tuples of
  indices into calls sharing one initializer and its arguments), shapes (model.init's output)."""
  calls: list
  groups: list
  shapes: dict

  def draw(self, pkey, members):
    """The leaves calls[members] -> one stacked array; leaf i's key is fold_in(pkey, i)."""
    _, fn, args, kwargs = self.calls[members[0]]
    keys = jax.vmap(jax.random.fold_in, (None, 0))(pkey, jnp.asarray(members, jnp.uint32))
    return jax.vmap(lambda k: fn(k, *args, **kwargs))(keys)

  def assemble(self, stacks):
    """Stacks in group order -> {"params": nested dict} checked against model.init's shapes."""
    flat = {tuple(getattr(k, "key", k) for k in p): s
            for p, s in jax.tree_util.tree_leaves_with_path(self.shapes["params"])}
    tree = {}
    for members, vals in zip(self.groups, stacks):
      for j, i in enumerate(members):
        path, value, want = self.calls[i][0], vals[j], flat[self.calls[i][0]]
        if value.shape != want.shape or value.dtype != want.dtype:
          raise ValueError(f"{'/'.join(path)}: drew {value.shape} {value.dtype}, model.init makes "
                           f"{want.shape} {want.dtype}")
        node = tree
        for k in path[:-1]:
          node = node.setdefault(k, {})
        node[path[-1]] = value
    return {"params": tree}

  def draw_all(self, pkey):
    return self.assemble([self.draw(pkey, m) for m in self.groups])


def init_plan(model, key, example, **kw) -> InitPlan:
  """Records model.init's initializers (abstractly) and groups the equal ones.
  Raises ValueError when model.init would create anything but plain-array "params"."""
  shapes, calls = record_param_inits(model, key, example, **kw)
  if set(shapes) != {"params"}:
    raise ValueError(f"fast_init handles only 'params'; model.init creates {sorted(shapes)}")
  paths = {tuple(getattr(k, "key", k) for k in p)
           for p, _ in jax.tree_util.tree_leaves_with_path(shapes["params"])}
  if len(calls) != len(paths) or any(c[0] not in paths for c in calls):
    raise ValueError("recorded initializers do not match the parameter tree (boxed or shared params?)")
  groups = {}
  for i, (path, fn, args, kwargs) in enumerate(calls):
    groups.setdefault((_init_signature(fn), _frozen(args), _frozen(kwargs)), []).append(i)
  return InitPlan(calls, [tuple(m) for m in groups.values()], shapes)


def fast_init(model, key, example, *, out_shardings=None, **kw):
  """`model.init(key, example, **kw)` ({"params": ...}) with few compiled subgraphs.

  Same tree, shapes, dtypes and per-leaf initializers as model.init; each leaf gets its own key
  (fold_in(params key, leaf index in path order)), so values differ from model.init's. Groups of
  equal (initializer, arguments) are drawn by one jax.vmap over their keys. Off the CPU: one jit
  (out_shardings as given). On the CPU one small jit per group, so no program holds two of the
  orthogonal inits' LAPACK QR calls (jaxlib 0.10 CPU deadlocks running them concurrently;
  shared/notes/stack-probe.md); shardings are then applied with device_put.
  key: a key, or a dict of rngs with "params" (the one the initializers use)."""
  plan = init_plan(model, key, example, **kw)
  pkey = key["params"] if isinstance(key, dict) else key
  if jax.default_backend() == "cpu":
    params = plan.assemble([_compile(jax.jit(plan.draw, static_argnums=1).lower(pkey, m))(pkey)
                            for m in plan.groups])
    return params if out_shardings is None else jax.device_put(params, out_shardings)
  return _compile(jax.jit(plan.draw_all, out_shardings=out_shardings).lower(pkey))(pkey)


# The init program runs once and briefly: LLVM optimisation level 0 compiles it ~2.5x faster (CPU:
# 33 -> 13 s for the 200M draw); a backend that rejects the option compiles it as usual.
INIT_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


def _compile(lowered):
  try:
    return lowered.compile(compiler_options=INIT_COMPILER_OPTIONS)
  except Exception:  # noqa: BLE001 -- option unknown to this backend/version
    return lowered.compile()


def init_state(config, model, tx_fn, lm_params, example, repl):
  key = jax.random.key(config.seed)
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
  state = TrainState(jnp.zeros((), jnp.int32), params, jax.jit(tx.init, out_shardings=repl)(params))
  return state, tx, schedule, jax.random.fold_in(key, 2)


# ----------------------------------------------------------------------------- main loop
def train_and_evaluate(config, workdir: str | Path, log=print) -> dict:
  """Trains config.num_train_steps steps in `workdir` (resuming from its latest checkpoint);
  returns a summary dict (also written to <workdir>/summary.json)."""
  t_run = time.perf_counter()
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
