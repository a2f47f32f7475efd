"""Training throughput benchmark: samples/s and MFU of the BC train step, and the input pipeline.

  python -m benchmarks.train                  # GPU: VIMA 200M, 20M, 2M, bf16, batch 128, t_pad 8
  python -m benchmarks.train --dataset data/real --lm-path cache/minilm --pretrained-lm
  python -m benchmarks.train --tiny --sizes 2M --steps 3 --max-seconds 240    # CPU check
  python -m benchmarks.train --sizes 200M --dropout threefry,rbg,off         # dropout-PRNG A/B

Per size it appends rows to benchmarks/results.csv (benchmarks/results.py::append):
  train_bc compile_s (trace + lower + compile), step_s, samples_per_s (trajectories/s), mfu and
  mfu_xla (when the device's peak is known); input_pipeline samples_per_s (through the training
  iterator), headroom (pipeline rate / train-step rate; > 1: the step never waits on input) and
  headroom_from_batch_cost (workers / mean per-batch cost: what the workers give, a core each).
The train step runs on one fixed batch made by the real pipeline (padded to --t-pad steps) so
that it measures compute only; the pipeline is timed separately through the same grain iterator
that training uses, with --workers processes.

Dataset: --dataset DIR, or by default a SYNTHETIC dataset (vimajax.gen --source synthetic, the
same shapes as simulated episodes; throughput does not depend on the pixels) written once to
runs/bench-synthetic. Language model: by default a randomly initialised encoder of
all-MiniLM-L6-v2's shape (`lm.random_init`; same FLOPs, no weight file; the tokenizer still comes
from the minilm package or cache/minilm, see models.language.minilm_path); --pretrained-lm loads
the weights.

FLOPs: matmul FLOPs (2*M*N*K of every dot/conv) of the whole train step's jaxpr after dead-code
elimination (forward, backward and optimiser; frozen-LM weight gradients, which are zeroed and so
never computed by XLA, drop out), see benchmarks.model.matmul_flops; MFU = flops / (step_s *
peak_bf16 * devices). XLA's cost-analysis count is recorded as mfu_xla.
Dropout (`--dropout`, as benchmarks.model's): each variant compiles and times the train step on
the same batch: threefry / rbg / unsafe_rbg = `config.prng_impl` of the run's dropout key
(train_lib.dropout_key), off = train_step(deterministic=True). The train_bc rows carry it as
config `dropout`; the input pipeline is timed once per size and its headroom is against the first
variant's step time. The state carries over from variant to variant (donated buffers).
Budget: sizes run in the order given and a size is skipped once --max-seconds is spent; the
variants of a size share its train-step timing budget.
"""
from __future__ import annotations

import argparse
import functools
import os
import sys
import time

import jax
import numpy as np

from benchmarks.results import RESULTS
from benchmarks.model import (DROPOUT_VARIANTS, cpu_safe_dispatch, jaxpr_matmul_flops,
                              jaxpr_random_bits, parse_dropout, peak_flops, timed_loop, xla_flops)

SYNTHETIC_DIR = "runs/bench-synthetic"


def make_config(size: str, args):
  from train.configs import base
  values = {"batch_size": args.batch, "t_buckets": (args.t_pad,), "dataset": args.dataset,
            "progress": False, "num_workers": args.workers, "bucket_window": 1,
            "lm.random_init": not args.pretrained_lm, "lm.path": args.lm_path,
            "model.attention": args.attention}
  if args.tiny:
    values |= {"lm.tiny": True, "lm.random_init": False, "model.vit_width": 32,
               "model.vit_layers": 1, "model.vit_heads": 2, "model.vit_output_dim": 32,
               "model.bbox_hidden": 32}
  return base.override(base.make_config("vima", size), values)


def synthetic_dataset(log=print) -> str:
  """A synthetic dataset for throughput only (written once; labelled SYNTHETIC in its manifest)."""
  from vimajax.gen import generate
  generate(SYNTHETIC_DIR, episodes_per_task=10, source="synthetic", num_envs=16, progress=False,
           log=log)
  return SYNTHETIC_DIR


def dce_matmul_flops(jaxpr) -> int:
  """Matmul FLOPs of a jaxpr after dead-code elimination of unused values (the plain jaxpr where
  this jax has no dce_jaxpr)."""
  try:
    from jax._src.interpreters import partial_eval as pe
    jaxpr, _ = pe.dce_jaxpr(jaxpr, [True] * len(jaxpr.outvars))
  except Exception as e:  # noqa: BLE001 -- internal API; the count then includes dead matmuls
    print(f"benchmarks.train: no DCE ({type(e).__name__}: {e}); FLOPs include unused values")
  return jaxpr_matmul_flops(jaxpr)


def bench_size(size, args, root, budget_s, log=print) -> dict:
  from benchmarks.results import append
  from train import input_pipeline as ip
  from train import optim, train_lib
  from train.configs import base
  cfg = make_config(size, args)
  mc, model, lm_params = train_lib.build_model(cfg)
  spec = ip.make_spec(cfg, mc)
  lengths = ip.lengths_of(root)
  ids = np.arange(len(lengths))[lengths <= args.t_pad]
  if not len(ids):
    raise SystemExit(f"no episodes of <= {args.t_pad} steps in {root}")
  mesh = train_lib.make_mesh()
  from jax.sharding import NamedSharding, PartitionSpec as P
  repl, data_sh = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
  host_batch, _ = next(ip.train_batches(root, ids, spec, 0, 1, 0, 1, 1))
  batch = train_lib.to_global(host_batch, data_sh)
  t0 = time.perf_counter()
  state, tx, _, dkey = train_lib.init_state(cfg, model, lambda p: optim.make_optimizer(p, cfg),
                                            lm_params, batch, repl)
  init_s = time.perf_counter() - t0
  log(f"{size}: init {init_s:.1f} s", flush=True)
  n_train, n_frozen = optim.trainable_count(state.params, cfg)
  dev = jax.devices()[0]
  peak = peak_flops(dev)
  box = {"state": state}
  timed = []
  variants = getattr(args, "variants", None) or ["threefry"]
  for variant in variants:
    det = variant == "off"
    key = dkey if det else train_lib.dropout_key(base.override(cfg, {"prng_impl": variant}))
    step = functools.partial(train_lib.train_step, model=model, tx=tx, deterministic=det)
    fn = jax.jit(step, in_shardings=(repl, data_sh, repl), out_shardings=(repl, repl),
                 donate_argnums=(0,))
    t0 = time.perf_counter()
    traced = fn.trace(box["state"], batch, key)
    flops = dce_matmul_flops(traced.jaxpr.jaxpr)
    bits = jaxpr_random_bits(traced.jaxpr.jaxpr)
    if timed and flops != timed[0]["flops"]:
      raise RuntimeError(f"{size}: matmul FLOPs differ between dropout={timed[0]['dropout']} "
                         f"({timed[0]['flops']}) and dropout={variant} ({flops})")
    compiled = traced.lower().compile()
    compile_s = time.perf_counter() - t0
    log(f"{size} dropout={variant}: compiled in {compile_s:.1f} s", flush=True)

    def one(compiled=compiled, key=key):
      box["state"], box["m"] = compiled(box["state"], batch, key)
      return box["state"]

    step_s, n_timed = timed_loop(one, args.warmup, args.steps, 0.6 * budget_s / len(variants))
    mfu = flops / (step_s * peak * jax.device_count()) if peak else None
    timed.append({"dropout": variant, "flops": flops, "flops_xla": xla_flops(compiled),
                  "random_bits": bits, "compile_s": compile_s, "step_s": step_s,
                  "n_timed": n_timed, "mfu": mfu, "loss": float(box["m"]["loss"])})
  # The input pipeline alone, through the training iterator with the training config's workers,
  # read threads and prefetch. Batches in flight (workers x (threads + prefetch)) are made ahead
  # while the first one waits for worker start-up; they are skipped (within a share of the budget)
  # so that they do not inflate the timed rate.
  n_skip = args.workers * (cfg.num_threads + cfg.prefetch) + 1
  n_pipe = max(4, 2 * args.workers)
  it = ip.train_batches(root, ids, spec, 1, 1 + n_skip + n_pipe, args.workers, cfg.num_threads,
                        cfg.prefetch)
  t0 = time.perf_counter()
  make_s = [next(it)[1]["make_s"]]
  while len(make_s) < n_skip and time.perf_counter() - t0 < 0.3 * budget_s:
    make_s.append(next(it)[1]["make_s"])
  skipped = len(make_s)
  t1 = time.perf_counter()
  t_first = t1 - t0
  n_got = 0
  while n_got < n_pipe and (n_got < 2 or time.perf_counter() - t1 < 0.3 * budget_s):
    make_s.append(next(it)[1]["make_s"])
    n_got += 1
  pipe_s = (time.perf_counter() - t1) / n_got
  t_close = time.perf_counter()
  n_stopped = ip.close_batches(it)
  log(f"{size}: pipeline closed ({n_stopped} workers) in {time.perf_counter() - t_close:.1f} s", flush=True)
  del it
  step_s = timed[0]["step_s"]  # the pipeline's headroom is against the first variant
  leaves = jax.tree_util.tree_leaves_with_path(box["state"].params)  # the first state was donated
  n_lm = sum(x.size for p, x in leaves if getattr(p[0], "key", None) == "lm")
  n_all = sum(x.size for _, x in leaves)
  tokens = args.batch * args.t_pad * (2 * cfg.obs_slots + 1)
  conf = {"model": "vima", "size": size, "batch": args.batch, "t_pad": args.t_pad,
          "dtype": mc.dtype, "attention": mc.attention, "devices": jax.device_count(),
          "tiny": args.tiny,
          "trainable_params": n_train, "frozen_params": n_frozen, "lm": cfg.lm.name,
          "lm_weights": ("tiny-random" if cfg.lm.tiny else
                         "random-init" if cfg.lm.random_init else "pretrained"),
          "workers": args.workers, "threads": cfg.num_threads, "prefetch": cfg.prefetch,
          "pipeline_skipped": skipped, "pipeline_in_flight": n_skip - 1,
          "six_n_tokens": 6 * (n_all - n_lm) * tokens,
          "init_s": round(init_s, 2), "dataset": root, "pipeline_batches": n_got,
          "pipeline_startup_s": round(t_first, 2),
          "batch_make_s_mean": round(float(np.mean(make_s)), 4)}

  def row(bench, metric, value, unit, conf, backend=dev.platform):
    append(bench, metric, value, unit, backend=backend, num_envs=args.batch, config=conf,
           path=args.results)

  for t in timed:
    c = conf | {"dropout": t["dropout"], "random_bits_per_step": t["random_bits"],
                "matmul_flops_per_step": t["flops"], "xla_flops_per_step": t["flops_xla"],
                "timed_steps": t["n_timed"], "loss": t["loss"]}
    row("train_bc", "compile_s", t["compile_s"], "s", c)
    row("train_bc", "step_s", t["step_s"], "s", c)
    row("train_bc", "samples_per_s", args.batch / t["step_s"], "trajectories/s", c)
    if t["mfu"] is not None:
      row("train_bc", "mfu", t["mfu"], "fraction", c)
      row("train_bc", "mfu_xla", t["flops_xla"] / (t["step_s"] * peak * jax.device_count()),
          "fraction", c)
  c = conf | {"dropout": timed[0]["dropout"]}
  row("input_pipeline", "samples_per_s", args.batch / pipe_s, "trajectories/s", c, "host")
  row("input_pipeline", "headroom", step_s / pipe_s, "x train step", c, "host")
  # what the workers could deliver with a core each: workers / per-batch cost
  row("input_pipeline", "headroom_from_batch_cost", step_s * args.workers / np.mean(make_s),
      "x train step", c, "host")
  return {"size": size, "variants": timed, "pipeline_s": pipe_s, "headroom": step_s / pipe_s,
          "make_s": float(np.mean(make_s))}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m benchmarks.train", description=__doc__.split("\n")[0])
  p.add_argument("--sizes", default="200M,20M,2M", help="comma-separated VIMA sizes, in run order")
  p.add_argument("--batch", type=int, default=128)
  p.add_argument("--t-pad", type=int, default=8, help="steps per padded episode")
  p.add_argument("--steps", type=int, default=20, help="timed steps at most")
  p.add_argument("--warmup", type=int, default=3)
  p.add_argument("--workers", type=int, default=max(1, min(12, (os.cpu_count() or 2) - 4)),
                 help="grain worker processes for the pipeline")
  p.add_argument("--dataset", default="", help=f"default: a synthetic dataset in {SYNTHETIC_DIR}")
  p.add_argument("--lm-path", default="", help="folder with tokenizer.json (+ weights); "
                 "default: the minilm package, else cache/minilm")
  p.add_argument("--pretrained-lm", action="store_true", help="load the MiniLM weights")
  p.add_argument("--tiny", action="store_true", help="CPU check: stand-in encoders (see tests)")
  p.add_argument("--dropout", default="threefry",
                 help=f"comma-separated dropout variants of {list(DROPOUT_VARIANTS)} (threefry / "
                 "rbg / unsafe_rbg: config.prng_impl; off: no dropout), timed in this order")
  p.add_argument("--attention", default="softmax",
                 help="controller attention (models.controller.ATTENTION): softmax | flash | xla "
                 "| cudnn (xla and cudnn have no attention-weight dropout: --dropout off)")
  p.add_argument("--results", default=RESULTS, help="CSV the rows are appended to")
  p.add_argument("--max-seconds", type=float, default=150.0,
                 help="budget for all sizes, compile included")
  a = p.parse_args(argv)
  try:
    a.variants = parse_dropout(a.dropout)
    from models.controller import check_attention
    check_attention(a.attention)
  except ValueError as e:
    p.error(str(e))
  if a.attention in ("xla", "cudnn") and set(a.variants) != {"off"}:
    p.error(f"--attention {a.attention} has no attention-weight dropout: use --dropout off")
  if a.tiny and a.batch == 128:
    a.batch = 8
  cpu_safe_dispatch()
  from absl import flags as absl_flags
  if not absl_flags.FLAGS.is_parsed():  # grain's worker processes read absl flags
    absl_flags.FLAGS.mark_as_parsed()
  t_start = time.perf_counter()
  from benchmarks.results import device_name
  print(f"benchmarks.train on {device_name()} x {jax.device_count()}, peak bf16 "
        f"{peak_flops() or 'unknown'} FLOP/s", flush=True)
  root = a.dataset or synthetic_dataset()
  todo = [s.strip() for s in a.sizes.split(",")]
  for i, size in enumerate(todo):
    left = a.max_seconds - (time.perf_counter() - t_start)
    if left <= 0:
      print(f"{size}: skipped, --max-seconds {a.max_seconds:g} spent", flush=True)
      continue
    r = bench_size(size, a, root, budget_s=0.3 * left / (len(todo) - i))
    for v in r["variants"]:
      mfu = "n/a" if v["mfu"] is None else f"{100 * v['mfu']:.1f}%"
      print(f"{size} dropout={v['dropout']}: {a.batch / v['step_s']:.1f} traj/s, step "
            f"{v['step_s'] * 1e3:.1f} ms, MFU {mfu} ({v['flops'] / 1e12:.3f} matmul TFLOP/step, "
            f"XLA {v['flops_xla'] / 1e12:.3f}; {v['random_bits']:.4g} random bits), compile "
            f"{v['compile_s']:.1f} s", flush=True)
    print(f"{size}: pipeline {r['pipeline_s'] * 1e3:.1f} ms/batch (headroom {r['headroom']:.2f}x "
          f"vs dropout={r['variants'][0]['dropout']}, {r['make_s'] * 1e3:.0f} ms per batch per "
          f"worker); elapsed {time.perf_counter() - t_start:.0f} s", flush=True)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
