"""gpt-decoder ablation (spec §10.6): VIMA's object tokens with the prompt prepended to a causal GPT.

Run (size = one of 2M 4M 9M 20M 43M 92M 200M; default 2M):
  python -m train.bc --config gpt_decoder:20M --workdir runs/gpt_decoder_20m
Quick smoke run:  python -m train.bc --config gpt_decoder:2M,quick

Expect: below cross-attention VIMA, the gap shrinking with size (paper figure only, §10.6).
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
  c = base.make_config("gpt_decoder", size, quick=quick)
  # [prompt (<=192), SEP, 18 object slots + 1 action per step x 16 steps] must fit 512.
  with c.unlocked():
    c.model.max_prompt_len = 192
  return c
