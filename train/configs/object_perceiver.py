"""Object-Perceiver ablation (spec §10.6): VIMA's object tokens -> Perceiver -> 4 latents -> cross-attention.

Run (size = one of 2M 4M 9M 20M 43M 92M 200M; default 2M):
  python -m train.bc --config object_perceiver:20M --workdir runs/object_perceiver_20m
Quick smoke run:  python -m train.bc --config object_perceiver:2M,quick

Expect: below VIMA at every size (paper figure only, no numbers, §10.6).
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
  c = base.make_config("object_perceiver", size, quick=quick)
  return c
