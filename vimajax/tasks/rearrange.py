"""Task 04 `rearrange` (spec §7.4): rearrange the objects to the pictured scene.

Per reset: n in {1, 2, 3} with p = (0.4, 0.4, 0.2) dragged objects (slots 0..2, active if i < n),
a distractor in slot 3 only when n = 1. The n objects are placed at random poses (the targets),
then moved in reverse order to start poses kept apart from every target (§7.0 keep-apart rule).
With probability 0.5 (n = 1) the distractor is a *conflict*: spawned on the target, with an
oracle-only goal 0 that moves it to a free pose kept apart from the targets; else it sits at such
a pose. Goals 1..3: object i -> its target (target yaw kept; position only, `pos_eps` 0.1).
Policy A; the distractor check runs once the required goals are done. `params` = (n, conflict).
Task 05 reuses `sample_scene`.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from vimajax.assets import encyclopedia as enc
from vimajax.layout import MAX_OBJECTS, SUCTION
from vimajax.tasks import base, placement as pl, prompts

NAME = "rearrange"
EE = SUCTION
TEMPLATE = "Rearrange to this {scene}."
MAX_DRAGGED = 3
DISTRACTOR = 3  # slot of the distractor
N_PROBS = (0.4, 0.4, 0.2)
CONFLICT_RATE = 0.5


@dataclasses.dataclass(frozen=True)
class Config:
  possible_dragged_obj: tuple[str, ...] = enc.D19
  possible_dragged_obj_texture: tuple[str, ...] = enc.T49
  distractor_obj_texture: tuple[str, ...] = enc.T49  # always T49, whatever the partition
  pos_eps: float = 0.1
  oracle_max_steps: int = 5


def default_config() -> Config:
  return Config()


def sample_scene(rs: base.Stream, cfg):
  """The §7.4 scene. Returns a dict: scene (start poses), target (target scene), n, conflict,
  away_xy / away_yaw (the conflict goal's target), ok."""
  drag, dtex = base.ids(cfg.possible_dragged_obj), base.tex_ids(cfg.possible_dragged_obj_texture)
  xtex = base.tex_ids(cfg.distractor_obj_texture)
  u = rs.uniform()
  n = 1 + (u >= N_PROBS[0]).astype(jnp.int32) + (u >= N_PROBS[0] + N_PROBS[1]).astype(jnp.int32)
  sc = pl.empty_scene(ee=EE)
  for i in range(MAX_DRAGGED):
    t, tex = pl.choice(rs, drag), pl.choice(rs, dtex)
    sc = pl.place(rs, sc, i, t, base.sample_size(rs, t), tex, False, active=i < n)
  target = sc
  t_ref, t_size = sc.ref_xy(), sc.sample_size
  is_dragged = (jnp.arange(MAX_OBJECTS) < MAX_DRAGGED) & sc.active

  def apart(size):
    return lambda xy: pl.apart_ok(xy, size, t_ref, t_size, is_dragged)

  for i in reversed(range(MAX_DRAGGED)):
    sc = pl.move(rs, sc, i, apart(sc.sample_size[i]))
  # Distractor (n = 1): another type, any texture of the distractor pool.
  xt, ok_t = pl.choice_masked(rs, drag, ~pl.isin(jnp.asarray(drag), sc.obj_type[:1]))
  xx = pl.choice(rs, xtex)
  xsz = base.sample_size(rs, xt)
  single = n == 1
  conflict = single & (rs.uniform() < CONFLICT_RATE)
  clean = pl.place(rs, sc, DISTRACTOR, xt, xsz, xx, False, active=single & ~conflict,
                   candidate_ok=apart(xsz))
  on_target = pl.put(sc, DISTRACTOR, xt, xsz, xx, False, target.pos[0, :2], target.yaw[0],
                     active=conflict)
  sc = jax.tree.map(lambda a, b: jnp.where(conflict, a, b), on_target, clean)
  away_xy, away_yaw, ok_away = pl.sample_free(rs, sc, jnp.linalg.norm(xsz[:2]), apart(xsz))
  away_ref = away_xy + base.rot2(away_yaw, jnp.asarray(base.ORIGIN)[xt][:2])
  ok = sc.ok & (ok_t | ~single) & (ok_away | ~conflict)
  return dict(scene=sc, target=target, n=n, conflict=conflict, away_ref=away_ref,
              away_yaw=away_yaw, ok=ok)


def rearrange_goals(parts) -> base.Goals:
  """Goal 0: the oracle-only conflict move; goals 1..3: object i -> its target."""
  target, sc = parts["target"], parts["scene"]
  goals = base.Goals.empty().set(0, obj=DISTRACTOR, pos=parts["away_ref"], yaw=parts["away_yaw"],
                                 valid=parts["conflict"], oracle_only=True)
  t_ref = target.ref_xy()
  for i in range(MAX_DRAGGED):
    goals = goals.set(1 + i, obj=i, pos=t_ref[i], yaw=target.yaw[i], valid=i < parts["n"])
  return goals


def scene_prompt(parts) -> base.PromptSpec:
  """The scene image: every dragged object at its target pose, nothing else."""
  img = parts["target"]
  img = img.replace(active=img.active & (jnp.arange(MAX_OBJECTS) < MAX_DRAGGED))
  return prompts.build_spec([], [("scene", prompts.SCENE, img.layout())])


def sample(key, cfg: Config) -> base.Episode:
  parts = sample_scene(base.Stream(key), cfg)
  sc = parts["scene"]
  distractor = jnp.arange(MAX_OBJECTS) == DISTRACTOR
  return base.make_episode(NAME, key, sc, rearrange_goals(parts), distractor, cfg.pos_eps,
                           scene_prompt(parts), params=(parts["n"], parts["conflict"]),
                           ok=parts["ok"])


init_state = base.init_state
evaluate = functools.partial(base.evaluate_generic, policy="A", first_only_workspace=False,
                             distractor_when_done=True)
oracle = base.oracle_generic


def prompt(episode) -> str:
  return TEMPLATE
