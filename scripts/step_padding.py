"""How much of a training batch's time axis is real: oracle episode lengths against `t_buckets`.

    PYTHONPATH=. python scripts/step_padding.py --episodes-per-task 128 --buckets "4,8,16" "1,2,4,8,16"

Samples train-partition episodes of every training task, runs the oracle with the kinematic
executor (lengths close to the physics ones; benchmarks/oracles_h100_2026-12-14_train.md has
those), resamples the lengths to a dataset of `--dataset-size` episodes and builds the training
`BatchPlan` (batch 128, window 16, as `train/configs/base.py`). Per bucket set: the fraction of
padded step slots that hold a real step, and how many batches get each padded length (each
length is one train-step compilation). The per-step work (observation crops through the ViT,
the controller's history) scales with the padded length.
"""
from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from eval import protocol
from train.input_pipeline import BatchPlan, t_bucket
from vimajax import policy as pol
from vimajax import rollout as ro
from vimajax.rollout_queue import make_runner
from vimajax.tasks.partitions import PARTITIONS


def oracle_lengths(per_task: int, num_envs: int = 256, seed: int = 5) -> np.ndarray:
  """Steps of the oracle's successful episodes of the training tasks -> int [N]."""
  ts = ro.TaskSet(list(PARTITIONS["train"]), "train")
  jobs, eps, keys, ok, _ = protocol._sample_level(ts, ro.make_sampler(ts), ts.names, per_task,
                                                  num_envs, seed)
  run = make_runner(ts, pol.oracle_policy(ts), ro.KinematicExecutor(), num_envs=num_envs,
                    queue=1, include_oracle_goals=True)
  steps, succ = np.zeros(len(jobs), np.int32), np.zeros(len(jobs), bool)
  for s in range(0, len(jobs), num_envs):
    idx = np.arange(s, min(s + num_envs, len(jobs)))
    pad = np.concatenate([idx, np.repeat(idx[-1:], num_envs - len(idx))])
    rec = jax.device_get(run(jax.tree.map(lambda x: jnp.asarray(x[pad]), eps), None,
                             jnp.asarray(keys[pad]), len(idx)))
    steps[idx], succ[idx] = np.asarray(rec.steps)[:len(idx)], np.asarray(rec.final_success)[:len(idx)]
  return steps[ok & succ]


def padding_use(lengths, buckets, batch_size: int = 128, window: int = 16, seed: int = 0):
  """-> (real / padded step slots over one epoch, {padded length: batches})."""
  plan = BatchPlan(np.arange(len(lengths)), lengths, batch_size, window, seed)
  real = padded = 0
  used: dict[int, int] = {}
  for s in range(plan.per_epoch):
    b = lengths[plan.batch(s)]
    t = t_bucket(int(b.max()), buckets)
    real, padded = real + int(b.sum()), padded + t * len(b)
    used[t] = used.get(t, 0) + 1
  return real / padded, dict(sorted(used.items()))


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--episodes-per-task", type=int, default=128)
  p.add_argument("--dataset-size", type=int, default=20000)
  p.add_argument("--buckets", nargs="+", default=["4,8,16", "1,2,4,8,16"])
  a = p.parse_args(argv)
  lengths = oracle_lengths(a.episodes_per_task)
  print(f"{len(lengths)} oracle episodes, mean {lengths.mean():.2f} steps, "
        f"histogram {np.bincount(lengths).tolist()}")
  data = np.random.default_rng(0).choice(lengths, a.dataset_size)
  for spec in a.buckets:
    buckets = tuple(sorted(int(x) for x in spec.split(",")))
    frac, used = padding_use(data, buckets)
    print(f"t_buckets {buckets}: {frac:.3f} of the padded step slots are real; batches per "
          f"padded length {used}")
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
