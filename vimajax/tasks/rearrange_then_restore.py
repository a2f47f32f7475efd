"""Task 05 `rearrange_then_restore` (spec §7.5): rearrange to the pictured scene, then restore.

Scene as task 04 (`rearrange.sample_scene`). Goals: 0 the oracle-only conflict move, 1..3 object
i -> its target, 4..6 restore goals (object -> its start pose) in a random permutation of the n
objects, 7 the oracle-only "restore the conflict distractor" goal (never required). Two phases:
while fewer than n goals were removed, goals 4..7 are hidden; then every goal is tested (Policy A;
removed oracle-only goals count in data-generation mode). Success and failure as task 04, the
distractor check covering target and start poses. `params` = (n, conflict).
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from vimajax.assets import encyclopedia as enc
from vimajax.layout import MAX_OBJECTS, SUCTION
from vimajax.tasks import base, prompts
from vimajax.tasks import rearrange as r4

NAME = "rearrange_then_restore"
EE = SUCTION
TEMPLATE = "Rearrange objects to this setup {scene} and then restore."
RESTORE = 4  # first restore goal slot
RESTORE_DISTRACTOR = 7


@dataclasses.dataclass(frozen=True)
class Config:
  possible_dragged_obj: tuple[str, ...] = enc.D19
  possible_dragged_obj_texture: tuple[str, ...] = enc.T49
  distractor_obj_texture: tuple[str, ...] = enc.T49
  pos_eps: float = 0.1
  oracle_max_steps: int = 8


def default_config() -> Config:
  return Config()


def sample(key, cfg: Config) -> base.Episode:
  rs = base.Stream(key)
  parts = r4.sample_scene(rs, cfg)
  sc, n = parts["scene"], parts["n"]
  goals = r4.rearrange_goals(parts)
  # Restore goals: the n active objects in random order, then the unused slots.
  order = jnp.argsort(jnp.where(jnp.arange(r4.MAX_DRAGGED) < n, rs.gumbel((r4.MAX_DRAGGED,)),
                                jnp.inf))
  start_ref = sc.ref_xy()
  for k in range(r4.MAX_DRAGGED):
    i = order[k]
    goals = goals.set(RESTORE + k, obj=i, pos=start_ref[i], yaw=sc.yaw[i], valid=k < n)
  goals = goals.set(RESTORE_DISTRACTOR, obj=r4.DISTRACTOR, pos=sc.ref_xy()[r4.DISTRACTOR],
                    yaw=sc.yaw[r4.DISTRACTOR], valid=parts["conflict"], oracle_only=True)
  distractor = jnp.arange(MAX_OBJECTS) == r4.DISTRACTOR
  spec = r4.scene_prompt(parts)
  return base.make_episode(NAME, key, sc, goals, distractor, cfg.pos_eps, spec,
                           params=(n, parts["conflict"]), ok=parts["ok"])


init_state = base.init_state


def evaluate(episode: base.Episode, state: base.TaskState, obj_pos, obj_quat, include_oracle_goals):
  n = episode.params[0]
  restore_phase = state.n_removed >= n
  tested = restore_phase | (jnp.arange(base.MAX_GOALS) < RESTORE)
  return base.evaluate_generic(episode, state, obj_pos, obj_quat, include_oracle_goals, policy="A",
                               first_only_workspace=False, distractor_when_done=True, tested=tested)


oracle = base.oracle_generic


def prompt(episode) -> str:
  return TEMPLATE
