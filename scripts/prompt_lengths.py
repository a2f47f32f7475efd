"""Prompt lengths in the agent's raw LM slots over sampled episodes of every level's tasks.

    PYTHONPATH=. python scripts/prompt_lengths.py --episodes-per-task 60 [--lm minilm] [--json F]

Per (level, task): word tokens, prompt images and raw slots = words + tokens_per_image x images
(tokens_per_image = 2 views x `prompt_slots` objects, the bound `models.vima.check_prompt_fits`
applies), mean and max. Episodes come from the protocol's sampler and evaluation keys, so the
figures are those of `eval.protocol` prompts; what `config.model.max_prompt_len` must hold.
"""
from __future__ import annotations

import argparse
import json

import jax
import numpy as np

from eval import protocol
from train import input_pipeline
from train.configs import base
from vimajax import rollout as ro
from vimajax.tasks import prompts as pr


def lengths(level: str, tokenizer, tokens_per_image: int, per_task: int) -> dict:
  """-> {task: dict(n, words_max, images_max, slots_mean, slots_max)} for one level."""
  ts, _ = protocol.level_taskset(level)
  jobs, eps, _, ok, _ = protocol._sample_level(ts, ro.make_sampler(ts), ts.names, per_task, 64,
                                               protocol.EVAL_SEED)
  rows = {n: [] for n in ts.names}
  for i, (name, _) in enumerate(jobs):
    if not ok[i]:
      continue
    ep = jax.tree.map(lambda x: x[i], eps)
    names = [pr.PLACEHOLDER_NAMES[n] for n in np.asarray(ep.prompt.names) if n >= 0]
    items = tokenizer.tokenize_prompt(ts.prompt(ep), names)
    words = sum(isinstance(x, int) for x in items)
    images = len(items) - words
    rows[name].append((words, images, words + tokens_per_image * images))
  out = {}
  for name, r in rows.items():
    a = np.asarray(r).reshape(-1, 3)
    out[name] = dict(n=len(a), words_max=int(a[:, 0].max(initial=0)),
                     images_max=int(a[:, 1].max(initial=0)),
                     slots_mean=float(a[:, 2].mean()) if len(a) else None,
                     slots_max=int(a[:, 2].max(initial=0)))
  return out


def main(argv=None) -> int:
  p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  p.add_argument("--levels", default="L1..L4")
  p.add_argument("--episodes-per-task", type=int, default=60)
  p.add_argument("--lm", default="minilm", help="tokenizer of this language model (minilm | t5)")
  p.add_argument("--json", default=None)
  a = p.parse_args(argv)
  cfg = base.make_config("vima", "2M")
  tpi = 2 * cfg.prompt_slots
  tok = input_pipeline.tokenizer_for(a.lm, None)
  res = {lv: lengths(lv, tok, tpi, a.episodes_per_task) for lv in protocol.parse_levels(a.levels)}
  for lv, cells in res.items():
    for name, c in cells.items():
      print(f"{lv} {name:28s} n={c['n']:4d} words<={c['words_max']:3d} images<={c['images_max']} "
            f"slots mean {c['slots_mean']:6.1f} max {c['slots_max']:4d}")
  worst = max(c["slots_max"] for cells in res.values() for c in cells.values())
  print(f"longest prompt: {worst} slots (tokens per image {tpi})")
  if a.json:
    with open(a.json, "w") as f:
      json.dump(dict(tokens_per_image=tpi, lm=a.lm, levels=res, longest=worst), f, indent=1)
  return 0


if __name__ == "__main__":
  raise SystemExit(main())
