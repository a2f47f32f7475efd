"""Input pipeline: stored episodes -> padded `models.Batch`es, with grain prefetch (spec §9).

The sample stream is a pure function of (seed, step): `BatchPlan.batch(step)` gives the global
batch's episode ids, and `BatchMaker(step)` reads, tokenises, augments and pads them. grain maps
`MapDataset.range(start, stop)` through `BatchMaker` with reader threads and (optionally) worker
processes, so resuming at step s replays exactly the batches s, s+1, ... of an uninterrupted run.

* Order (`BatchPlan`): epoch e = a seeded permutation of the training episodes (repeated when there
  are fewer than a batch). Bucketing: each window of `bucket_window` batches is sorted by episode
  length and cut into batches, then the batches of the epoch are shuffled. Each batch is padded in
  time to the smallest of `t_buckets` holding its longest episode (one compiled shape per bucket).
* Conversion (`episode_arrays`): HWC crops -> CHW, object slots padded to `obs_slots` per view,
  steps >= num_steps masked (`step_mask`), the prompt string tokenised by the language model's
  tokenizer into the model's item layout (`models.make_prompt_layout`), prompt objects kept in
  `prompt_slots` per view.
* Object augmentation (§9.4, `augment`): per valid step, n ~ Cat(probs) extra objects; each is a
  random box (side uniform in [min_box, max_box] px) in a random view of that step's RGB frame,
  cropped and area-resized like a real object (vimajax.data.objects) and put in the first free
  slot of that view. The draws come from (seed, step, batch row), never from global state.
* Multi-host: each process builds only its rows [p * B / P, (p + 1) * B / P) of the global batch.
"""
from __future__ import annotations

import collections
import dataclasses
import time

import grain
import numpy as np

from models import vima as mv
from models.language import LANGUAGE_MODELS, PromptTokenizer
from vimajax.data import objects as dobj
from vimajax.data import open_dataset, schema
from vimajax.data.reader import decode_prompt
from train.pipeline_close import close_batches  # noqa: F401 -- part of this module's API

OBJECT_FIELDS = ("obj_crop", "obj_bbox", "obj_mask", "asset_crop", "asset_bbox", "asset_obj_mask")
FRAME_FIELDS = ("rgb", "asset_rgb")
BASE_FIELDS = ("num_steps", "num_assets", "asset_name", "prompt_bytes", "prompt_len", "ee",
               "action_bins")
SPLIT_SEED = 20230601  # the held-out split does not move with config.seed


@dataclasses.dataclass(frozen=True)
class PipelineSpec:
  """Static shapes and options of the batches (from the train config and the model config)."""

  batch_size: int  # global batch
  t_buckets: tuple
  obs_slots: int
  prompt_slots: int
  max_prompt_items: int
  max_prompt_len: int
  tokens_per_image: int
  objects: bool  # feed object crops (VIMA-style models)
  frames: bool  # feed RGB frames (image baselines)
  aug_probs: tuple = (1.0,)
  min_box: int = 8
  max_box: int = 64
  bucket_window: int = 16
  seed: int = 0
  lm_name: str = "minilm"
  lm_path: str = ""
  allow_incomplete: bool = False  # read the committed shards of an interrupted generation


def make_spec(config, model_cfg) -> PipelineSpec:
  """PipelineSpec from the train config and the `ModelConfig`."""
  m = model_cfg.model
  objects, frames = m in ("vima", "object_perceiver", "gpt_decoder"), m in ("gato", "flamingo", "gpt")
  patches = (model_cfg.frame_hw[0] // model_cfg.frame_patch) * (model_cfg.frame_hw[1] // model_cfg.frame_patch)
  tpi = {"vima": 2 * config.prompt_slots, "gpt_decoder": 2 * config.prompt_slots,
         "object_perceiver": model_cfg.perceiver_latents, "flamingo": model_cfg.perceiver_latents,
         "gato": 2 * patches, "gpt": 1}[m]
  probs = tuple(float(p) for p in config.aug.probs)
  if abs(sum(probs) - 1) > 1e-6 or min(probs) < 0:
    raise ValueError(f"aug.probs must be a distribution, got {probs}")
  if not 1 <= config.aug.min_box <= config.aug.max_box:
    raise ValueError(f"need 1 <= aug.min_box <= aug.max_box, got {config.aug.min_box}, {config.aug.max_box}")
  return PipelineSpec(config.batch_size, tuple(sorted(config.t_buckets)), config.obs_slots,
                      config.prompt_slots, config.max_prompt_items, model_cfg.max_prompt_len, tpi,
                      objects, frames, probs, config.aug.min_box, config.aug.max_box,
                      max(1, config.bucket_window), config.seed, config.lm.name, config.lm.path,
                      bool(config.get("allow_incomplete_dataset", False)))


def t_bucket(n: int, buckets) -> int:
  """Smallest bucket >= n."""
  for b in buckets:
    if n <= b:
      return int(b)
  raise ValueError(f"episode of {n} steps exceeds the largest t_bucket {max(buckets)}")


def split_indices(n: int, val_fraction: float) -> tuple[np.ndarray, np.ndarray]:
  """(train, val) episode ids: a fixed-seed permutation's first round(n * f) ids are held out."""
  if not 0 <= val_fraction < 1:
    raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
  perm = np.random.default_rng(SPLIT_SEED).permutation(n)
  n_val = int(round(n * val_fraction))
  if val_fraction > 0:
    n_val = min(max(n_val, 1), n - 1)
  return np.sort(perm[n_val:]), np.sort(perm[:n_val])


class BatchPlan:
  """Which episodes form the global batch of each step (see module docstring)."""

  def __init__(self, indices, lengths, batch_size: int, window: int, seed: int):
    self.indices, self.lengths = np.asarray(indices), np.asarray(lengths)
    if len(self.indices) == 0:
      raise ValueError("no training episodes")
    self.batch_size, self.window, self.seed = batch_size, window, seed
    self.per_epoch = max(1, len(self.indices) // batch_size)
    self._cache: collections.OrderedDict = collections.OrderedDict()

  def _epoch(self, e: int) -> np.ndarray:
    if e in self._cache:
      return self._cache[e]
    rng = np.random.default_rng([self.seed, e, 0xB17C])
    n, need = len(self.indices), self.per_epoch * self.batch_size
    order = np.concatenate([rng.permutation(n) for _ in range(-(-need // n))])[:need]
    span = self.window * self.batch_size
    for a in range(0, need, span):
      w = order[a:a + span]
      order[a:a + span] = w[np.argsort(self.lengths[w], kind="stable")]
    plan = self.indices[order.reshape(self.per_epoch, self.batch_size)]
    plan = plan[rng.permutation(self.per_epoch)]
    self._cache[e] = plan
    while len(self._cache) > 2:
      self._cache.popitem(last=False)
    return plan

  def batch(self, step: int) -> np.ndarray:
    """Global batch of `step`: episode ids [batch_size]."""
    e, b = divmod(int(step), self.per_epoch)
    return self._epoch(e)[b]


def tokenizer_for(name: str, path: str = "") -> PromptTokenizer:
  """The prompt tokenizer alone (no weights) of a `models.language` registry entry."""
  if name not in LANGUAGE_MODELS:
    raise ValueError(f"unknown language model {name!r}; valid: {list(LANGUAGE_MODELS)}")
  spec = LANGUAGE_MODELS[name]
  if not path and spec.default_path is None:
    raise ValueError(f"language model {name!r} needs config.lm.path")
  root = path or spec.default_path()
  return PromptTokenizer(f"{root}/tokenizer.json", spec.end_token, spec.begin_token, spec.pad_token)


def _chw(x):
  return np.moveaxis(x, -1, -3)


def _pad_slots(x, n: int, axis: int):
  if x.shape[axis] > n:
    raise ValueError(f"{x.shape[axis]} slots do not fit {n}")
  pad = [(0, 0)] * x.ndim
  pad[axis] = (0, n - x.shape[axis])
  return np.pad(x, pad)


def episode_arrays(ep: dict, t_pad: int, spec: PipelineSpec, tok: PromptTokenizer) -> dict:
  """One stored (untrimmed) episode -> the model's per-episode arrays (no leading batch axis)."""
  T = int(ep["num_steps"])
  steps = np.arange(t_pad) < T
  out = {"ee": np.full((t_pad,), int(ep["ee"]), np.int32),
         "actions": np.where(steps[:, None], ep["action_bins"][:t_pad], 0).astype(np.int32),
         "step_mask": steps}
  names = [schema.PLACEHOLDER_NAMES[int(a)] for a in ep["asset_name"][:int(ep["num_assets"])]]
  items = tok.tokenize_prompt(decode_prompt(ep["prompt_bytes"], ep["prompt_len"]), names)
  out["item_type"], out["word"], out["image"] = mv.make_prompt_layout(
      items, spec.max_prompt_items, {n: i for i, n in enumerate(names)})
  if spec.objects:
    s = spec.obs_slots
    m = ep["obj_mask"][:t_pad] & steps[:, None, None]
    out["obs_crops"] = _pad_slots(_chw(ep["obj_crop"][:t_pad]) * m[..., None, None, None], s, 2)
    out["obs_bbox"] = _pad_slots(ep["obj_bbox"][:t_pad].astype(np.int32) * m[..., None], s, 2)
    out["obs_mask"] = _pad_slots(m, s, 2)
    np_, am = spec.prompt_slots, ep["asset_obj_mask"]
    if am[:, :, np_:].any():
      raise ValueError(f"a prompt image has more than prompt_slots={np_} objects in a view")
    out["prompt_crops"] = _chw(ep["asset_crop"][:, :, :np_])
    out["prompt_bbox"] = ep["asset_bbox"][:, :, :np_].astype(np.int32)
    out["prompt_mask"] = am[:, :, :np_]
  if spec.frames:
    out["obs_rgb"] = _chw(ep["rgb"][:t_pad]) * steps[:, None, None, None, None]
    out["prompt_rgb"] = _chw(ep["asset_rgb"])
  return out


def augment(arr: dict, num_steps: int, rng: np.random.Generator, spec: PipelineSpec, rgb_of) -> int:
  """Adds false-positive objects in place (§9.4); rgb_of() -> frames [F, V, H, W, 3] (read lazily).
  Returns the number of objects added."""
  counts = rng.choice(len(spec.aug_probs), size=num_steps, p=spec.aug_probs)
  if not counts.any():
    return 0
  rgb, added = rgb_of(), 0
  _, _, h, w, _ = rgb.shape
  for t in np.flatnonzero(counts):
    for _ in range(int(counts[t])):
      v = int(rng.integers(2))
      bh, bw = (int(rng.integers(spec.min_box, spec.max_box + 1)) for _ in range(2))
      bh, bw = min(bh, h), min(bw, w)
      y0, x0 = int(rng.integers(0, h - bh + 1)), int(rng.integers(0, w - bw + 1))
      free = np.flatnonzero(~arr["obs_mask"][t, v])
      if not len(free):
        raise ValueError(f"no free object slot for augmentation; raise obs_slots ({spec.obs_slots})")
      k = free[0]
      crop = dobj.resize_area(dobj.pad_to_square(rgb[t, v, y0:y0 + bh, x0:x0 + bw]))
      arr["obs_crops"][t, v, k] = _chw(crop)
      arr["obs_bbox"][t, v, k] = (x0 + (bw - 1) // 2, y0 + (bh - 1) // 2, bh - 1, bw - 1)
      arr["obs_mask"][t, v, k] = True
      added += 1
  return added


def to_batch(rows: list[dict]) -> mv.Batch:
  """Stacks per-episode arrays into a `models.Batch` of numpy arrays."""
  st = lambda k: np.stack([r[k] for r in rows]) if k in rows[0] else None
  prompt = mv.Prompt(st("item_type"), st("word"), st("image"),
                     mv.Images(st("prompt_crops"), st("prompt_bbox"), st("prompt_mask"),
                               st("prompt_rgb")))
  obs = mv.Images(st("obs_crops"), st("obs_bbox"), st("obs_mask"), st("obs_rgb"))
  return mv.Batch(prompt, obs, st("ee"), st("actions"), st("step_mask"))


class BatchMaker:
  """grain map transform: step -> (Batch of this process's rows, info). Picklable; the dataset and
  tokenizer are opened lazily in each worker."""

  def __init__(self, root, plan_or_ids, spec: PipelineSpec, augment_: bool, process_index: int = 0,
               process_count: int = 1):
    self.root, self.plan, self.spec, self.augment = str(root), plan_or_ids, spec, augment_
    if spec.batch_size % process_count:
      raise ValueError(f"batch_size {spec.batch_size} not divisible by {process_count} processes")
    local = spec.batch_size // process_count
    self.rows = slice(process_index * local, (process_index + 1) * local)
    self._ds = self._tok = None

  def __getstate__(self):
    return {k: v for k, v in self.__dict__.items() if k not in ("_ds", "_tok")}

  def __setstate__(self, state):
    self.__dict__.update(state, _ds=None, _tok=None)

  def ids(self, step: int) -> tuple[np.ndarray, np.ndarray]:
    """(episode ids [B_local], valid [B_local]); eval plans are lists of (ids, valid)."""
    if isinstance(self.plan, BatchPlan):
      ids = self.plan.batch(step)
      return ids[self.rows], np.ones(len(ids), bool)[self.rows]
    ids, valid = self.plan[step]
    return ids[self.rows], valid[self.rows]

  def __call__(self, step: int):
    t0 = time.perf_counter()
    if self._ds is None:  # grain's reader threads call this at once: _ds is set last
      self._tok = tokenizer_for(self.spec.lm_name, self.spec.lm_path)
      self._ds = open_dataset(self.root, allow_incomplete=self.spec.allow_incomplete)
    sp = self.spec
    fields = list(BASE_FIELDS) + (list(OBJECT_FIELDS) if sp.objects else []) + (
        list(FRAME_FIELDS) if sp.frames else [])
    ids, valid = self.ids(step)
    eps = [self._ds.episode(int(i), fields=fields, trim=False, decode=False) for i in ids]
    t_pad = t_bucket(max(int(e["num_steps"]) for e in eps), sp.t_buckets)
    rows, n_aug, aug_steps = [], np.zeros(len(ids), np.int32), 0
    for j, (i, ep) in enumerate(zip(ids, eps)):
      arr = episode_arrays(ep, t_pad, sp, self._tok)
      arr["step_mask"] &= valid[j]
      if self.augment and sp.objects and len(sp.aug_probs) > 1:
        rng = np.random.default_rng([sp.seed, int(step), self.rows.start + j, 0xA06])
        rgb_of = lambda i=i: self._ds.episode(int(i), fields=["rgb"], trim=False, decode=False)["rgb"]
        n_aug[j] = augment(arr, int(ep["num_steps"]), rng, sp, rgb_of)
      aug_steps += int(ep["num_steps"])
      rows.append(arr)
    batch = to_batch(rows)
    mv.check_prompt_fits(batch.prompt.item_type, sp.tokens_per_image, sp.max_prompt_len)
    info = {"step": int(step), "t_pad": t_pad, "n_aug": n_aug, "ids": ids,
            "valid_steps": int(batch.step_mask.sum()), "make_s": time.perf_counter() - t0}
    return batch, info


def lengths_of(root, allow_incomplete: bool = False) -> np.ndarray:
  """Steps of every episode [n] (of the committed shards, with allow_incomplete)."""
  ds = open_dataset(root, allow_incomplete=allow_incomplete)
  return np.asarray(ds.column("num_steps"), np.int64)


def train_batches(root, train_ids, spec: PipelineSpec, start: int, stop: int, num_workers: int = 0,
                  num_threads: int = 4, prefetch: int = 4, process_index: int = 0,
                  process_count: int = 1):
  """Iterator of (Batch, info) for steps start..stop-1 (augmented)."""
  lengths = lengths_of(root, spec.allow_incomplete)[train_ids]
  plan = BatchPlan(train_ids, lengths, spec.batch_size, spec.bucket_window, spec.seed)
  maker = BatchMaker(root, plan, spec, True, process_index, process_count)
  return _iterate(grain.MapDataset.range(start, stop).map(maker), num_workers, num_threads,
                  prefetch)


def eval_plan(ids, lengths, batch_size: int, max_batches: int = 0) -> list:
  """Held-out ids sorted by length, cut into batches; the last is filled with masked repeats."""
  ids = np.asarray(ids)[np.argsort(np.asarray(lengths), kind="stable")]
  out = []
  for a in range(0, len(ids), batch_size):
    chunk = ids[a:a + batch_size]
    valid = np.arange(batch_size) < len(chunk)
    out.append((np.resize(chunk, batch_size), valid))
  return out[:max_batches] if max_batches else out


def eval_batches(root, val_ids, spec: PipelineSpec, max_batches: int = 0, num_threads: int = 4,
                 process_index: int = 0, process_count: int = 1):
  """Iterator of (Batch, info) over the held-out split (no augmentation, fixed order)."""
  plan = eval_plan(val_ids, lengths_of(root, spec.allow_incomplete)[val_ids], spec.batch_size,
                   max_batches)
  maker = BatchMaker(root, plan, spec, False, process_index, process_count)
  return _iterate(grain.MapDataset.range(0, len(plan)).map(maker), 0, num_threads, num_threads)


def _iterate(ds, num_workers, num_threads, prefetch):
  threads = max(1, num_threads)
  it = ds.to_iter_dataset(grain.ReadOptions(num_threads=threads,
                                            prefetch_buffer_size=max(threads, prefetch)))
  if num_workers > 0:
    it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers,
                                                     per_worker_buffer_size=max(1, prefetch)))
  return iter(it)
