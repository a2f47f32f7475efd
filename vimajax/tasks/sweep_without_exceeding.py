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
(`sweeps.choose_push`).

Deviation: blocks of one pile are kept `pile_min_center_dist` apart (VIMA draws them independently
and lets them overlap, which PyBullet resolves by popping them apart at the first step).
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from vimajax.assets import encyclopedia as enc
from vimajax.layout import SPATULA
from vimajax.tasks import base, sweeps

NAME = "sweep_without_exceeding"
EE = SPATULA
TEMPLATE = "Sweep {det} {swept_obj} into {bounds} without exceeding {constraint}."


@dataclasses.dataclass(frozen=True)
class Config:
  possible_dragged_obj_texture: tuple[str, ...] = enc.T24  # swept blocks and distractors
  possible_base_obj_texture: tuple[str, ...] = enc.T25  # rectangle and line
  constraint_range: tuple[float, float] = (0.25, 0.6)
  swept_count_probs: tuple[float, float, float] = (0.5, 0.25, 0.25)  # easy, n = 1, 2, 3
  pile_min_center_dist: float = 0.045  # deviation, see module docstring (0 = VIMA)
  distractors_clear_of_zone: bool = True  # deviation: no distractor spawns reaching the zone
  oracle_max_steps: int = 8


def default_config() -> Config:
  return Config()


def sample(key, cfg: Config) -> base.Episode:
  return sweeps.sample_sweep(key, cfg, NAME, touching=False)


init_state = base.init_state
evaluate = sweeps.evaluate
constraint_check = sweeps.constraint_check


def make_oracle(avoid_collateral: bool = True):
  def oracle(key, episode, state, obj_pos, obj_quat) -> base.Action:
    x = episode.fparams[sweeps.F_TARGET_X]
    vima = jnp.stack([x, 0.0])  # the zone centre

    def candidates(xy):
      # The block stops CARRY_SHORT before the push end: aim past the zone centre by that much
      # so it ends there (VIMA's target leaves it short, off the zone when the line is far back).
      d = vima - xy
      d = d / jnp.maximum(jnp.linalg.norm(d), 1e-9)
      aims = jnp.array([[0.0, 0.0], [0.0, 0.04], [0.0, -0.04], [0.02, 0.0]]) + vima
      return aims + sweeps.CARRY_SHORT * d, jnp.float32(0.0), vima

    s, t = sweeps.choose_push(episode, state, obj_pos, obj_quat, candidates, avoid_collateral)
    return sweeps.to_action(obj_pos[s, :2], t)
  return oracle


oracle = make_oracle(True)  # deviation: pushes a block whose corridor is clear first
oracle_vima = make_oracle(False)  # VIMA's: always the first pending goal's block


def prompt(episode) -> str:
  """Host-side prompt string: the quantifier is substituted."""
  det = int(np.asarray(episode.prompt.words)[0])
  return TEMPLATE.replace("{det}", sweeps.DETS[det])
