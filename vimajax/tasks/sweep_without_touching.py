"""Task 13 `sweep_without_touching` (spec 7.13): push the quantified number of small blocks into
the three-sided rectangle without any swept block touching the short line in front of its
opening. End effector: spatula.

Geometry (easy): rectangle centre (0.39, 0), inside = zone x in (0.304, 0.476), y in (-0.15, 0.15);
line centre (0.496, 0), 0.04 x 0.1875. Rules as task 12 (`vimajax.tasks.sweeps`); both piles
spread over U[0, 0.18).

Oracle: the phase router of 7.13 on the block of the first pending goal -- in front of the line ->
sideways to the lane (0.623, ±0.19375); beside the line -> toward the robot (0.37, ±0.19375);
otherwise -> the rectangle centre (0.39, 0). Same pile-spacing deviation as task 12.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from vimajax.assets import encyclopedia as enc
from vimajax.layout import SPATULA
from vimajax.tasks import base, sweeps

NAME = "sweep_without_touching"
EE = SPATULA
TEMPLATE = "Sweep {det} {swept_obj} into {bounds} without touching {constraint}."


@dataclasses.dataclass(frozen=True)
class Config:
  possible_dragged_obj_texture: tuple[str, ...] = enc.T24
  possible_base_obj_texture: tuple[str, ...] = enc.T25
  constraint_length: float = 0.75  # easy overrides the default 1
  swept_count_probs: tuple[float, float, float] = (0.5, 0.25, 0.25)
  pile_min_center_dist: float = 0.045  # deviation (0 = VIMA)
  distractors_clear_of_zone: bool = True  # deviation: no distractor spawns reaching the zone
  oracle_max_steps: int = 14


def default_config() -> Config:
  return Config()


def sample(key, cfg: Config) -> base.Episode:
  return sweeps.sample_sweep(key, cfg, NAME, touching=True)


init_state = base.init_state
evaluate = sweeps.evaluate
constraint_check = sweeps.constraint_check


def make_oracle(avoid_collateral: bool = True):
  def oracle(key, episode, state, obj_pos, obj_quat) -> base.Action:
    s, t = sweeps.choose_push(episode, state, obj_pos, obj_quat, sweeps.phase_candidates_13,
                              avoid_collateral)
    return sweeps.to_action(obj_pos[s, :2], t)
  return oracle


oracle = make_oracle(True)  # deviation: pushes a block whose corridor is clear first
oracle_vima = make_oracle(False)  # VIMA's: always the first pending goal's block


def prompt(episode) -> str:
  """Host-side prompt string: the quantifier is substituted."""
  det = int(np.asarray(episode.prompt.words)[0])
  return TEMPLATE.replace("{det}", sweeps.DETS[det])
