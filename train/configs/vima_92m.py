"""VIMA-92M: the §9 recipe with the 92M controller (spec §6.7).

Run (one GPU or all local GPUs, data-parallel):
  python -m train.bc --config vima_92m --workdir runs/vima_92m
  python -m train.bc --config vima_92m --config.dataset=data/vima-10k --config.batch_size=128
Quick smoke run (200 steps, batch 16):  python -m train.bc --config vima_92m:quick

Expect: the loss falls from ~4.5 (uniform over 50/100 bins) within the 7K warm-up; validation
action-bin accuracy rises and keeps the best checkpoint under <workdir>/checkpoints/best. On the
paper's 650K-trajectory data the 92M VIMA reaches 79.3% L1 / 49.6% L4 simulator success
(spec vima-policy §11.1); on the small default dataset (synthetic until the simulator source lands)
only the training curves are meaningful.
"""
from train.configs import base


def get_config(arg: str | None = None):
  """arg "quick": a 200-step smoke run; anything else is an error."""
  if arg not in (None, "", "quick"):
    raise ValueError(f"unknown config argument {arg!r}; valid: 'quick'")
  return base.make_config("vima", "92M", quick=arg == "quick")
