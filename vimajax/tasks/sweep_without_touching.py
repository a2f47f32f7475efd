"""Task 13 `sweep_without_touching` (spec 7.13): push the quantified number of small blocks into
the three-sided rectangle without any swept block touching the short line in front of its
opening. End effector: spatula.

Geometry (easy): rectangle centre (0.39, 0), inside = zone x in (0.304, 0.476), y in (-0.15, 0.15);
line centre (0.496, 0), 0.04 x 0.1875. Rules as task 12 (`vimajax.tasks.sweeps`); both piles
spread over U[0, 0.18).

Oracle: the phase router of 7.13 on the block of the first pending goal -- in front of the line ->
sideways to the lane (0.623, ±0.19375); beside the line -> toward the robot (0.37, ±0.19375);
otherwise -> the rectangle centre (0.39, 0) (`oracle_vima`). Deviations as task 12
(`sweeps.SweepConfig`). The registry `oracle` also deviates: it takes the first pending block
(higher phase first) with a clean push (`sweep_oracle.choose_push`) among 12 targets per phase
(`sweep_geometry.CANDIDATES_13`): one where the block ends >= CLEARANCE (5 cm) from every other
movable block and >= LINE_MARGIN (3 cm) from the line (distractors as far from the zone). VIMA's
targets end every phase-3 block at (0.39, +-0.03) and every phase-2 block at one lane spot, so in
physics a later push shoved a placed block on (CPU, MJX-Warp: 49 of 160 episodes, up to 5 cm;
13 of 240 with these targets) or carried a parked one in. With the previous oracle (4 targets per phase,
no clearance) the H100 measured 93.7% (63 failures, cause unknown: the CPU did not reproduce
them, 240 of 240 succeeded).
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


# Deviation: a block with a clean push first, ending >= CLEARANCE from every other movable block
# (`sweep_oracle.push_is_clean`; in physics a block driven into one already placed shoves it on,
# and a block parked in the lane is carried in with the next) and with its sample points >=
# LINE_MARGIN from the line (distractors as far from the zone), among 12 targets per phase.
CLEARANCE = 0.05
LINE_MARGIN = 0.03
oracle = sweep_oracle.make_oracle(_candidates, True, CLEARANCE, LINE_MARGIN)
oracle_vima = sweep_oracle.make_oracle(_candidates, False)  # VIMA's: the first pending goal's block


def prompt(episode) -> str:
  return sweeps.prompt_text(episode, TEMPLATE)
