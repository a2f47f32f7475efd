"""VIMA-GPT baseline (spec §10.5): one ViT token per image, prompt prepended to a causal GPT.

Run (size = one of 2M 4M 9M 20M 43M 92M 200M; default 2M):
  python -m train.bc --config gpt:20M --workdir runs/gpt_20m
Quick smoke run:  python -m train.bc --config gpt:2M,quick

Expect (paper §11.1, L1 success %): 2M: 30.0, 4M: 37.0, 9M: 44.9, 20M: 48.5, 43M: 48.0, 92M: 47.9, 200M: 46.9.
Inputs are full RGB frames.
"""
from train.configs import base

SIZES = ("2M", "4M", "9M", "20M", "43M", "92M", "200M")


def get_config(arg: str | None = None):
  """arg "SIZE[,quick]"; an unknown size raises ValueError listing SIZES."""
  parts = [p for p in (arg or "").split(",") if p]
  quick = "quick" in parts
  rest = [p for p in parts if p != "quick"]
  size = rest[0] if rest else "2M"
  if size not in SIZES or len(rest) > 1:
    raise ValueError(f"unknown config argument {arg!r}; valid: SIZE[,quick] with SIZE in {SIZES}")
  c = base.make_config("gpt", size, quick=quick)
  return c
