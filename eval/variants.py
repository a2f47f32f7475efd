"""Robustness variants of the evaluation (vima-policy §11.5), deterministic from a key.

* `more_distractors`: one more distractor object through the task's config, where the task has a
  distractor count that can grow (the field is raised by one and the sampler is traced once with
  it; a task that rejects the value keeps its config and is reported as unsupported).
* `masked_prompt` ("incomplete prompts"): each text word is replaced, with probability `prob`, by
  the language model's unknown token (BERT "[UNK]", T5 "<unk>").
* `corrupted_prompt`: `max(1, round(prob * n_words))` random swaps of two text words.
Image placeholders (`{name}`) are never touched; punctuation stays in place. The paper gives no
rate [U]; `DEFAULT_PROB` = 0.2 is our choice.
"""
from __future__ import annotations

import dataclasses
import re

import jax
import numpy as np

from vimajax.tasks import TaskError, get_task

VARIANTS = ("more_distractors", "masked_prompt", "corrupted_prompt")
DEFAULT_PROB = 0.2
UNK_TOKENS = {"minilm": "[UNK]", "t5": "<unk>"}
# Config fields holding a workspace distractor count, in order of preference.
DISTRACTOR_FIELDS = ("num_distractors_obj", "num_distractors", "num_distractor_in_workspace",
                     "num_distractor_obj", "num_distractors_in_workspace")
_TOKEN = re.compile(r"\{[^{}]*\}|[A-Za-z0-9']+|[^A-Za-z0-9'{}]+|[{}]")


def check_variant(variant: str | None) -> str | None:
  if variant not in (None, "", "none") + VARIANTS:
    raise ValueError(f"unknown variant {variant!r}; valid: {', '.join(VARIANTS)}")
  return None if variant in (None, "", "none") else variant


def more_distractors(task_name: str, cfg):
  """-> (config with one more distractor, field name) or (cfg, None) where unsupported."""
  task = get_task(task_name)
  for field in DISTRACTOR_FIELDS:
    if not hasattr(cfg, field):
      continue
    new = dataclasses.replace(cfg, **{field: getattr(cfg, field) + 1})
    try:
      jax.eval_shape(lambda k: task.sample(k, new), jax.random.PRNGKey(0))
    except (TaskError, ValueError):
      return cfg, None
    return new, field
  return cfg, None


def _rng(key) -> np.random.Generator:
  data = np.asarray(jax.random.key_data(key) if jax.dtypes.issubdtype(
      getattr(key, "dtype", None), jax.dtypes.prng_key) else key, np.uint32).ravel()
  return np.random.default_rng([int(x) for x in data] + [0x5EED])


def _split(text: str):
  """-> tokens (concatenating them gives text) and the indices of the text words."""
  toks = _TOKEN.findall(text)
  if "".join(toks) != text:
    raise ValueError(f"cannot split prompt {text!r}")
  words = [i for i, t in enumerate(toks) if re.fullmatch(r"[A-Za-z0-9']+", t)]
  return toks, words


def mask_words(text: str, key, unk: str, prob: float = DEFAULT_PROB) -> str:
  toks, words = _split(text)
  hit = _rng(key).random(len(words)) < prob
  for i, h in zip(words, hit):
    if h:
      toks[i] = unk
  return "".join(toks)


def swap_words(text: str, key, prob: float = DEFAULT_PROB) -> str:
  toks, words = _split(text)
  if len(words) < 2:
    return text
  rng = _rng(key)
  for _ in range(max(1, int(round(prob * len(words))))):
    a, b = rng.choice(len(words), 2, replace=False)
    ia, ib = words[a], words[b]
    toks[ia], toks[ib] = toks[ib], toks[ia]
  return "".join(toks)


def prompt_transform(variant: str | None, lm_name: str = "minilm", prob: float = DEFAULT_PROB):
  """`transform(text, key) -> text` for the prompt variants, None otherwise."""
  variant = check_variant(variant)
  if variant == "masked_prompt":
    if lm_name not in UNK_TOKENS:
      raise ValueError(f"no unknown token for language model {lm_name!r}; valid: {list(UNK_TOKENS)}")
    return lambda text, key: mask_words(text, key, UNK_TOKENS[lm_name], prob)
  if variant == "corrupted_prompt":
    return lambda text, key: swap_words(text, key, prob)
  return None
