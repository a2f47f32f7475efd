"""Shared pieces of the training configs (configs as code, big_vision style).

`make_config(model, size)` returns a locked `ml_collections.ConfigDict` with every field of a BC run
and a one-line comment per field. The per-model/size files (`small.py`, `vima_20m.py`, `gato.py`,
...) call it and document the run command and the expected result. Fields are overridden on the
command line as `--config.field=value` (nested: `--config.model.dropout=0.0`); an unknown field is an
error because the dict is locked. `override(config, {"a.b": v})` does the same from Python.
"""
from __future__ import annotations

import dataclasses

import ml_collections

from models import sizes

DEFAULT_DATASET = "data/vima-small"
OBJECT_MODELS = ("vima", "object_perceiver", "gpt_decoder")  # models fed object crops
IMAGE_MODELS = ("gato", "flamingo", "gpt")  # models fed full RGB frames


def model_fields(model: str, size: str, **overrides) -> ml_collections.ConfigDict:
  """Every `models.sizes.ModelConfig` field of (model, size), as a ConfigDict (so each is
  overridable with --config.model.<field>=...)."""
  cfg = sizes.get_config(model, size, **overrides)
  return ml_collections.ConfigDict(dataclasses.asdict(cfg))


def make_config(model: str = "vima", size: str = "2M", quick: bool = False) -> ml_collections.ConfigDict:
  """The §9 recipe for `model` at `size`. quick=True: a few-minute smoke run (tiny steps)."""
  c = ml_collections.ConfigDict()
  c.name = f"{model}_{size.lower()}"  # run name: default workdir is runs/<name>
  # ---- model (every field of models.sizes.ModelConfig)
  c.model = model_fields(model, size, dtype="bfloat16", max_prompt_len=256)  # bf16 compute, fp32 params
  # ---- language model (spec §4.2)
  c.lm = ml_collections.ConfigDict()
  c.lm.name = "minilm"  # models.language registry: "minilm" (shipped) or "t5" (needs lm.path)
  c.lm.path = ""  # local Hugging-Face folder; "" = the registry default (minilm's package)
  c.lm.tiny = False  # True: random 2-layer 32-wide BERT stand-in (CPU tests only), minilm tokenizer
  c.lm.random_init = False  # True: the LM's architecture (config.json) randomly initialised, no
  # weight file needed (throughput runs; NOT the pretrained encoder of §4.2); tokenizer still read
  c.lm.n_trainable = 2  # last N layers fine-tuned, the rest frozen (§4.2)
  c.lm.layer_decay = 0.65  # MAE-style layer-wise lr decay factor ([U], §15 #8)
  c.lm.train_final_norm = False  # T5 final RMS norm trainable? ([U])
  # ---- data (spec §9.1)
  c.dataset = ""  # dataset directory; "" = DEFAULT_DATASET, generated first if missing
  c.allow_incomplete_dataset = False  # train on the committed shards of an interrupted generation
  c.val_dataset = ""  # held-out dataset directory; "" = hold out val_fraction of `dataset`
  c.val_fraction = 0.05  # fraction of episodes held out (every 1/f-th by a seeded permutation)
  c.gen = ml_collections.ConfigDict()  # how the default dataset is generated when missing
  c.gen.episodes_per_task = 16  # per training task (13 tasks) -> 208 episodes
  c.gen.source = "auto"  # vimajax.gen source: simulator if available, else synthetic
  c.gen.num_envs = 16  # episodes per generator call
  c.batch_size = 128  # global batch of trajectories (16/GPU x 8 GPUs in the paper, [I #9])
  # episodes padded in time to the smallest bucket >= longest in batch (one compile per bucket
  # used); (1, 2, 4, 8, 16) keeps ~81% of the padded step slots real on the oracle's lengths,
  # (4, 8, 16) 41% (scripts/step_padding.py)
  c.t_buckets = (1, 2, 4, 8, 16)
  c.bucket_window = 16  # length-sorting window, in batches (1 = no bucketing)
  c.obs_slots = 9  # object slots per view and step: MAX_OBJECTS + 1 augmentation slot
  c.prompt_slots = 8  # object slots per view of each prompt image
  c.max_prompt_items = 96  # words + images per prompt (layout rows, static)
  c.num_workers = 2  # grain worker processes (0 = threads in this process)
  c.num_threads = 4  # grain read threads per worker
  c.prefetch = 4  # batches prefetched per worker
  # ---- object augmentation (spec §9.4)
  c.aug = ml_collections.ConfigDict()
  c.aug.probs = (0.95, 0.05)  # Cat(K=2): P(n extra objects = k) per observation step
  c.aug.min_box = 8  # random false-positive box side, pixels (uniform in [min_box, max_box])
  c.aug.max_box = 64
  # ---- optimisation (spec §9.2)
  c.lr = 1e-4  # peak learning rate
  c.warmup_steps = 7000  # linear warm-up ([U] shape)
  c.cosine_steps = 17000  # cosine annealing after warm-up (total 24K, [U])
  c.end_lr_factor = 0.0  # final lr = end_lr_factor * lr ([U])
  c.weight_decay = 0.0  # AdamW decoupled weight decay
  c.b1 = 0.9  # Adam betas / eps: PyTorch defaults ([U])
  c.b2 = 0.999
  c.eps = 1e-8
  c.grad_clip = 1.0  # global-norm clip over trainable gradients
  c.num_train_steps = 24000  # total optimiser steps
  c.max_train_seconds = 0.0  # >0: wall-time budget from the start of the run; then a final
  # evaluation and checkpoint (a rerun resumes from there)
  c.seed = 0  # init, dropout, data order and augmentation all derive from (seed, step)
  c.prng_impl = "threefry"  # dropout-key PRNG (train.prng.PRNG_IMPLS): threefry (jax default,
  # bit-identical to older runs) | rbg | unsafe_rbg (XLA RngBitGenerator: cheaper bits on GPU)
  # ---- evaluation, checkpoints, logs
  c.eval_every = 1000  # validation action-accuracy every N steps (and at the end)
  c.eval_batches = 0  # 0 = the whole held-out split
  c.checkpoint_every = 1000  # latest checkpoint every N steps (async orbax)
  c.keep_best = True  # also keep the best checkpoint by validation accuracy
  c.log_every = 50  # metrics rows to CSV / TensorBoard every N steps
  c.progress = True  # tqdm progress bar
  c.halt_after_steps = 0  # >0: stop after this step (simulates an interruption; tests)
  # ---- scale
  c.distributed = ml_collections.ConfigDict()
  c.distributed.enabled = False  # call jax.distributed.initialize (multi-host)
  c.distributed.coordinator_address = ""  # "host:port" of process 0 ("" = auto-detect on clusters)
  c.distributed.num_processes = 0  # 0 = auto-detect
  c.distributed.process_id = -1  # -1 = auto-detect
  if quick:
    c.num_train_steps, c.warmup_steps, c.cosine_steps = 200, 20, 180
    c.eval_every = c.checkpoint_every = 100
    c.log_every = 10
    c.batch_size = 16
  c.lock()
  return c


def check_field(config: ml_collections.ConfigDict, path: str) -> None:
  """Raises ValueError naming the valid fields if dotted `path` is not a field of `config`."""
  node, parts = config, path.split(".")
  for i, p in enumerate(parts):
    if not isinstance(node, ml_collections.ConfigDict) or p not in node:
      where = ".".join(parts[:i]) or "config"
      valid = sorted(node.keys()) if isinstance(node, ml_collections.ConfigDict) else []
      raise ValueError(f"unknown config field {path!r} (no {p!r} in {where}); valid: {valid}")
    node = node[p]


def override(config: ml_collections.ConfigDict, values: dict) -> ml_collections.ConfigDict:
  """Returns a copy with dotted-path overrides {"lr": 1e-3, "model.dropout": 0.0}; an unknown
  field raises ValueError naming the valid fields at that level."""
  out = ml_collections.ConfigDict(config.to_dict())
  for path, value in values.items():
    check_field(out, path)
    node, parts = out, path.split(".")
    for i, p in enumerate(parts):
      if i == len(parts) - 1:
        old = node[p]
        node[p] = type(old)(value) if isinstance(old, (int, float, str)) and not isinstance(
            old, bool) and not isinstance(value, type(old)) else value
      else:
        node = node[p]
  out.lock()
  return out
