"""VIMA-Gato baseline (spec §10.3): ViT patch tokens, prompt prepended to a causal GPT.

Run (size = one of 2M 4M 9M 20M 43M 92M 200M; default 2M):
  python -m train.bc --config gato:20M --workdir runs/gato_20m
Quick smoke run:  python -m train.bc --config gato:2M,quick

Expect (paper §11.1, L1 success %): 2M: 37.6, 4M: 42.6, 9M: 44.2, 20M: 46.1, 43M: 49.5, 92M: 57.0, 200M: 58.0.
Inputs are full RGB frames (Images.rgb), so the dataset must store RGB.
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
  c = base.make_config("gato", size, quick=quick)
  # [prompt (<=224), SEP, 16 tokens + 1 action per step x 16 steps] must fit 512 positions.
  with c.unlocked():
    c.model.max_prompt_len = 224
  return c
