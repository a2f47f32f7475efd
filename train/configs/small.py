"""VIMA-2M (`small`): the default BC config, spec vima-policy §9 recipe.

Run (one GPU or all local GPUs, data-parallel):
  python -m train.bc --config small --workdir runs/vima_2m
  python -m train.bc --config small --config.dataset=data/vima-10k --config.batch_size=128
Quick smoke run (200 steps, batch 16):  python -m train.bc --config small:quick

Expect: the loss falls from ~4.5 (uniform over 50/100 bins) within the 7K warm-up; validation
action-bin accuracy rises and keeps the best checkpoint under <workdir>/checkpoints/best. On the
paper's 650K-trajectory data the 2M VIMA reaches 76.5% L1 / 25.7% L4 simulator success
(spec vima-policy §11.1); on the small default dataset (synthetic until the simulator source lands)
only the training curves are meaningful.
"""
from train.configs import base


def get_config(arg: str | None = None):
  """arg "quick": a 200-step smoke run; anything else is an error."""
  if arg not in (None, "", "quick"):
    raise ValueError(f"unknown config argument {arg!r}; valid: 'quick'")
  return base.make_config("vima", "2M", quick=arg == "quick")
