"""VIMA-Flamingo baseline (spec §10.4): ViT patches -> Perceiver (4 latents) -> cross-attention.

Run (size = one of 2M 4M 9M 20M 43M 92M 200M; default 2M):
  python -m train.bc --config flamingo:20M --workdir runs/flamingo_20m
Quick smoke run:  python -m train.bc --config flamingo:2M,quick

Expect (paper §11.1, L1 success %): 2M: 42.4, 4M: 48.9, 9M: 45.6, 20M: 46.6, 43M: 47.0, 92M: 47.2, 200M: 47.4.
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
  c = base.make_config("flamingo", size, quick=quick)
  return c
