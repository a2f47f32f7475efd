"""Task 01 `visual_manipulation` (spec §7.1): put the pictured object into the pictured container.

Slots: 0 container (fixed), 1 dragged object, 2 distractor. One goal (dragged -> container origin),
Policy F, position only (`pos_eps` 0.1). Task 07 reuses `sample_scene` with grey prompt images and a
geometry-excluding distractor.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from vimajax.assets import encyclopedia as enc
from vimajax.layout import SUCTION
from vimajax.tasks import base, placement as pl, prompts

NAME = "visual_manipulation"
EE = SUCTION
TEMPLATE = "Put the {dragged_obj_1} into the {base_obj}."


@dataclasses.dataclass(frozen=True)
class Config:
  possible_dragged_obj: tuple[str, ...] = enc.D19  # dragged types
  possible_base_obj: tuple[str, ...] = enc.B6  # container types
  possible_dragged_obj_texture: tuple[str, ...] = enc.T24
  possible_base_obj_texture: tuple[str, ...] = enc.T25
  num_distractors_obj: int = 1  # 0 or 1
  pos_eps: float = 0.1
  oracle_max_steps: int = 3


def default_config() -> Config:
  return Config()


def sample_scene(rs: base.Stream, cfg, *, exclude_distractor_by_geometry: bool):
  """Container, dragged object and distractor (§7.1 steps 1-4). Returns (scene, goals, distractor)."""
  if cfg.num_distractors_obj not in (0, 1):
    raise base.TaskError(f"num_distractors_obj must be 0 or 1, got {cfg.num_distractors_obj}")
  drag, bas = base.ids(cfg.possible_dragged_obj), base.ids(cfg.possible_base_obj)
  dtex, btex = base.tex_ids(cfg.possible_dragged_obj_texture), base.tex_ids(
      cfg.possible_base_obj_texture)
  base_tex, drag_tex = pl.choice(rs, btex), pl.choice(rs, dtex)
  ct = pl.choice(rs, bas)
  csz = base.sample_size(rs, ct)
  sc = pl.place(rs, pl.empty_scene(ee=EE), 0, ct, csz, base_tex, True)
  dt = pl.choice(rs, drag)
  dsz = base.sample_size(rs, dt)
  sc = pl.place(rs, sc, 1, dt, dsz, drag_tex, False, candidate_ok=pl.hollow_rule(sc, dsz))

  types = jnp.concatenate([jnp.asarray(drag), jnp.asarray(bas)])
  texs = jnp.concatenate([jnp.asarray(dtex), jnp.asarray(btex)])
  allowed = ~((types[:, None] == ct) & (texs[None, :] == base_tex))
  allowed &= ~((types[:, None] == dt) & (texs[None, :] == drag_tex))
  if exclude_distractor_by_geometry:
    allowed &= ((types != ct) & (types != dt))[:, None]
  xt, xx, ok_pair = pl.choice_pair(rs, types, texs, allowed)
  xsz = base.sample_size(rs, xt)
  movable = jnp.asarray(base.MOVABLE)[xt]
  hollow_x = jnp.asarray(base.HOLLOW)[xt]
  ref = sc.ref_xy()
  slot1 = jnp.arange(sc.active.shape[0]) == 1
  slot0 = jnp.arange(sc.active.shape[0]) == 0
  # Both ways: a hollow distractor must not surround the dragged object, and a rigid distractor
  # must not lie inside a hollow container.
  keeps_dragged_out = lambda xy: pl.apart_ok(xy, xsz, ref, sc.sample_size, slot1 & hollow_x)
  rule = pl.both(keeps_dragged_out, pl.hollow_rule(sc, xsz, mask=slot0 & movable))
  has_x = cfg.num_distractors_obj > 0
  sc = pl.place(rs, sc, 2, xt, xsz, xx, ~movable, active=has_x, candidate_ok=rule)
  sc = sc.replace(ok=sc.ok & (ok_pair | (not has_x)))

  goals = base.Goals.empty().set(0, obj=1, pos=sc.ref_xy()[0], yaw=sc.yaw[0])
  distractor = jnp.zeros(sc.active.shape, bool).at[2].set(has_x)
  return sc, goals, distractor


def sample(key, cfg: Config) -> base.Episode:
  sc, goals, distractor = sample_scene(base.Stream(key), cfg, exclude_distractor_by_geometry=False)
  spec = prompts.build_spec([], [
      ("dragged_obj_1", prompts.OBJECT, prompts.object_image(sc.obj_type[1], sc.size[1],
                                                             sc.texture[1])),
      ("base_obj", prompts.OBJECT, prompts.object_image(sc.obj_type[0], sc.size[0], sc.texture[0])),
  ])
  return base.make_episode(NAME, key, sc, goals, distractor, cfg.pos_eps, spec)


init_state = base.init_state
evaluate = functools.partial(base.evaluate_generic, policy="F", first_only_workspace=True,
                             distractor_when_done=False)
oracle = base.oracle_generic


def prompt(episode) -> str:
  """Host-side prompt string of one episode."""
  return TEMPLATE
