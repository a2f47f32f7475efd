"""Task 13 `sweep_without_touching` (spec 7.13): push the quantified number of small blocks into
the three-sided rectangle without any swept block touching the short line in front of its
opening. End effector: spatula.

Geometry (easy): rectangle centre (0.39, 0), inside = zone x in (0.304, 0.476), y in (-0.15, 0.15);
line centre (0.496, 0), 0.04 x 0.1875. Rules as task 12 (`vimajax.tasks.sweeps`); both piles
spread over U[0, 0.18).

Oracle: the phase router of 7.13 on the block of the first pending goal -- in front of the line ->
sideways to the lane (0.623, ±0.19375); beside the line -> toward the robot (0.37, ±0.19375);
otherwise -> the rectangle centre (0.39, 0). Deviations as task 12 (`sweeps.SweepConfig`).
"""
from __future__ import annotations

import dataclasses

from vimajax.layout import SPATULA
from vimajax.tasks import base, sweep_oracle, sweeps

NAME = "sweep_without_touching"
EE = SPATULA
TEMPLATE = "Sweep {det} {swept_obj} into {bounds} without touching {constraint}."


@dataclasses.dataclass(frozen=True)
class Config(sweeps.SweepConfig):
  constraint_length: float = 0.75  # easy overrides the default 1
  oracle_max_steps: int = 14


def default_config() -> Config:
  return Config()


def sample(key, cfg: Config) -> base.Episode:
  return sweeps.sample_sweep(key, cfg, NAME, touching=True)


init_state = base.init_state
evaluate = sweeps.evaluate
constraint_check = sweeps.constraint_check


def _candidates(episode):
  del episode  # the router depends on the block's position only
  return sweeps.phase_candidates_13


oracle = sweep_oracle.make_oracle(_candidates, True)  # deviation: a block with a clean push first
oracle_vima = sweep_oracle.make_oracle(_candidates, False)  # VIMA's: the first pending goal's block


def prompt(episode) -> str:
  return sweeps.prompt_text(episode, TEMPLATE)
