"""Training throughput benchmark: samples/s and MFU of the BC train step, and the input pipeline.

  python -m benchmarks.train                         # VIMA 2M, 20M, 200M, bf16, batch 128, t_pad 8
  python -m benchmarks.train --sizes 20M --batch 64 --steps 30 --t-pad 16
  python -m benchmarks.train --tiny                  # CPU check: stand-in encoders, batch 8

Per size it appends rows to benchmarks/results.csv (benchmarks/results.py::append):
  train_step compile_s, step_s, samples_per_s (trajectories/s), mfu (when the device's peak is
  known), and input_pipeline samples_per_s with the pipeline's headroom over the train step.
The train step runs on one fixed batch (made by the real pipeline from the dataset, padded to
--t-pad steps) so that it measures compute only; the pipeline is timed separately through the same
grain iterator that training uses. FLOPs are XLA's count for the whole step (forward, backward and
optimiser over all devices, frozen-LM gradients included) from the lowered, unpartitioned program.
MFU = flops / (step_s * peak_bf16 * devices).
"""
from __future__ import annotations

import argparse
import functools
import time

import jax
import numpy as np

PEAK_BF16 = {"H100": 989.4e12, "H200": 989.4e12, "A100": 312e12, "L4": 121e12, "A10G": 125e12}


def peak_flops(device) -> float | None:
  kind = getattr(device, "device_kind", "")
  for k, v in PEAK_BF16.items():
    if k in kind:
      return v
  return None


def make_config(size: str, batch: int, t_pad: int, dataset: str, tiny: bool, workers: int):
  from train.configs import base
  values = {"batch_size": batch, "t_buckets": (t_pad,), "dataset": dataset, "progress": False,
            "num_workers": workers, "bucket_window": 1}
  if tiny:
    values |= {"lm.tiny": True, "model.vit_width": 32, "model.vit_layers": 1,
               "model.vit_heads": 2, "model.vit_output_dim": 32, "model.bbox_hidden": 32}
  return base.override(base.make_config("vima", size), values)


def bench_size(size, args, log=print) -> dict:
  from benchmarks.results import append
  from train import input_pipeline as ip
  from train import optim, train_lib
  cfg = make_config(size, args.batch, args.t_pad, args.dataset, args.tiny, args.workers)
  root = train_lib.resolve_dataset(cfg, log)
  mc, model, lm_params = train_lib.build_model(cfg)
  spec = ip.make_spec(cfg, mc)
  n = len(ip.lengths_of(root))
  ids = np.arange(n)[ip.lengths_of(root) <= args.t_pad]
  if not len(ids):
    raise SystemExit(f"no episodes of <= {args.t_pad} steps in {root}")
  mesh = train_lib.make_mesh()
  from jax.sharding import NamedSharding, PartitionSpec as P
  repl, data_sh = NamedSharding(mesh, P()), NamedSharding(mesh, P("data"))
  host_batch, _ = next(ip.train_batches(root, ids, spec, 0, 1, 0, 1, 1))
  batch = train_lib.to_global(host_batch, data_sh)
  state, tx, _, dkey = train_lib.init_state(cfg, model, lambda p: optim.make_optimizer(p, cfg),
                                            lm_params, batch, repl)
  n_train, n_frozen = optim.trainable_count(state.params, cfg)
  fn = jax.jit(functools.partial(train_lib.train_step, model=model, tx=tx),
               in_shardings=(repl, data_sh, repl), out_shardings=(repl, repl), donate_argnums=(0,))
  t0 = time.perf_counter()
  lowered = fn.lower(state, batch, dkey)
  cost = lowered.cost_analysis()
  cost = cost[0] if isinstance(cost, (list, tuple)) else cost
  flops = float((cost or {}).get("flops", float("nan")))
  compiled = lowered.compile()
  compile_s = time.perf_counter() - t0
  for _ in range(args.warmup):
    state, m = compiled(state, batch, dkey)
  jax.block_until_ready(state)
  t0 = time.perf_counter()
  for _ in range(args.steps):
    state, m = compiled(state, batch, dkey)
  jax.block_until_ready(state)
  step_s = (time.perf_counter() - t0) / args.steps
  sps = args.batch / step_s
  dev = jax.devices()[0]
  peak = peak_flops(dev)
  mfu = flops / (step_s * peak * jax.device_count()) if peak else None
  # input pipeline alone, through the training iterator (grain threads / workers)
  n_pipe = max(4, args.steps // 2)
  it = ip.train_batches(root, ids, spec, 1, 1 + n_pipe, args.workers, cfg.num_threads, cfg.prefetch)
  next(it)  # first batch includes opening the dataset in the worker
  t0 = time.perf_counter()
  for _ in range(n_pipe - 1):
    next(it)
  pipe_s = (time.perf_counter() - t0) / (n_pipe - 1)
  conf = {"model": "vima", "size": size, "batch": args.batch, "t_pad": args.t_pad,
          "dtype": mc.dtype, "devices": jax.device_count(), "tiny": args.tiny,
          "trainable_params": n_train, "frozen_params": n_frozen, "lm": cfg.lm.name,
          "workers": args.workers, "flops_per_step": flops, "loss": float(m["loss"])}
  name = "train_bc"
  append(name, "compile_s", compile_s, "s", backend=dev.platform, config=conf)
  append(name, "step_s", step_s, "s", backend=dev.platform, config=conf)
  append(name, "samples_per_s", sps, "trajectories/s", backend=dev.platform, config=conf)
  if mfu is not None:
    append(name, "mfu", mfu, "fraction", backend=dev.platform, config=conf)
  append("input_pipeline", "samples_per_s", args.batch / pipe_s, "trajectories/s",
         backend="host", config=conf)
  append("input_pipeline", "headroom", step_s / pipe_s, "x train step", backend="host", config=conf)
  return {"size": size, "compile_s": compile_s, "step_s": step_s, "samples_per_s": sps,
          "mfu": mfu, "flops": flops, "pipeline_s": pipe_s, "headroom": step_s / pipe_s}


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m benchmarks.train", description=__doc__.split("\n")[0])
  p.add_argument("--sizes", default="2M,20M,200M", help="comma-separated VIMA sizes")
  p.add_argument("--batch", type=int, default=128)
  p.add_argument("--t-pad", type=int, default=8, help="steps per padded episode")
  p.add_argument("--steps", type=int, default=20, help="timed steps")
  p.add_argument("--warmup", type=int, default=3)
  p.add_argument("--workers", type=int, default=4, help="grain worker processes for the pipeline")
  p.add_argument("--dataset", default="", help="default: data/vima-small (generated if missing)")
  p.add_argument("--tiny", action="store_true", help="CPU check: stand-in encoders (see tests)")
  a = p.parse_args(argv)
  if a.tiny and a.batch == 128:
    a.batch = 8
  for size in a.sizes.split(","):
    r = bench_size(size.strip(), a)
    mfu = "n/a" if r["mfu"] is None else f"{100 * r['mfu']:.1f}%"
    print(f"{size}: {r['samples_per_s']:.1f} traj/s, step {r['step_s'] * 1e3:.1f} ms, MFU {mfu}, "
          f"pipeline {r['pipeline_s'] * 1e3:.1f} ms/batch (headroom {r['headroom']:.2f}x)")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
