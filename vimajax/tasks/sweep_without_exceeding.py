"""Task 12 `sweep_without_exceeding` (spec 7.12): push the quantified number of small blocks into
the three-sided rectangle's zone without any swept block crossing the line. End effector: spatula.

Geometry, slots, goals and rules: `vimajax.tasks.sweeps` (easy numbers). The line's centre x_c is
U(0.3425, 0.437); the zone is x in (x_c + 0.035, 0.56), y in (-0.135, 0.135); exactly the required
count must end up entirely (8 sample points) in the zone; a distractor point in the zone, a swept
point inside the line (latched by `constraint_check`, which the rollout calls every 25 physics
steps) or too many blocks fail.

Oracle (7.12): push the block of the first pending goal from its centre to the zone centre
(x = ((x_c + 0.02) + 0.545) / 2 + 0.015, y = 0), identity rotations (`oracle_vima`). The registry
`oracle` deviates to reach 100% on the kinematic model: it aims past the zone centre by the
distance the carried block stops short, and takes the first pending block whose push is clean
(`sweep_oracle.choose_push`): among six targets (the centre, y +-4 cm and +-8 cm, x +2 cm), one
where the block ends >= CLEARANCE from every other block.

Deviations shared with task 13: see `sweeps.SweepConfig` (pile spacing, distractors clear of the
zone).
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from vimajax.layout import SPATULA
from vimajax.tasks import base, sweep_oracle, sweeps

NAME = "sweep_without_exceeding"
EE = SPATULA
TEMPLATE = "Sweep {det} {swept_obj} into {bounds} without exceeding {constraint}."


@dataclasses.dataclass(frozen=True)
class Config(sweeps.SweepConfig):
  constraint_range: tuple[float, float] = (0.25, 0.6)  # where the line's centre x_c is drawn


def default_config() -> Config:
  return Config()


def sample(key, cfg: Config) -> base.Episode:
  return sweeps.sample_sweep(key, cfg, NAME, touching=False)


init_state = base.init_state
evaluate = sweeps.evaluate
constraint_check = sweeps.constraint_check


def _candidates(episode):
  vima = jnp.stack([episode.fparams[sweeps.F_TARGET_X], 0.0])  # the zone centre

  def candidates(xy):
    # The block stops CARRY_SHORT before the push end: aim past the zone centre by that much
    # so it ends there (VIMA's target leaves it short, off the zone when the line is far back).
    d = vima - xy
    d = d / jnp.maximum(jnp.linalg.norm(d), 1e-9)
    aims = jnp.array([[0.0, 0.0], [0.0, 0.04], [0.0, -0.04], [0.02, 0.0], [0.0, 0.08],
                      [0.0, -0.08]]) + vima
    return aims + sweeps.CARRY_SHORT * d, jnp.float32(0.0), vima
  return candidates


# Deviation: a block with a clean push first, ending >= CLEARANCE from every other block (two
# small-block widths: in physics a block pushed into a placed one shoves it on, onto the line).
CLEARANCE = 0.06
oracle = sweep_oracle.make_oracle(_candidates, True, CLEARANCE)
oracle_vima = sweep_oracle.make_oracle(_candidates, False)  # VIMA's: the first pending goal's block


def prompt(episode) -> str:
  return sweeps.prompt_text(episode, TEMPLATE)
