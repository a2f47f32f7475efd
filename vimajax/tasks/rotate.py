"""Task 03 `rotate` (spec §7.3): rotate the pictured object by θ degrees (clockwise: yaw - θ).

Slots: 0 dragged object, 1 distractor (same type pool, another texture); both rigid at random
poses. One goal: the object's spawn reference point with yaw spawn - θ and the type's symmetry;
Policy A, `pos_eps` 0.1 and 15°. `params` = (angle index,), `fparams` = (θ,), `prompt.words` =
(θ in integer degrees,).
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax.numpy as jnp
import numpy as np

from vimajax.assets import encyclopedia as enc
from vimajax.layout import SUCTION
from vimajax.tasks import base, placement as pl, prompts

NAME = "rotate"
EE = SUCTION
TEMPLATE = "Rotate the {dragged_obj} {angle_in_degree} degrees."


@dataclasses.dataclass(frozen=True)
class Config:
  possible_dragged_obj: tuple[str, ...] = enc.ASYM9
  possible_dragged_obj_texture: tuple[str, ...] = enc.T49
  possible_angles_of_rotation: tuple[float, ...] = tuple(math.pi / 6 * k for k in range(1, 6))
  num_distractors_obj: int = 1  # 0 or 1
  pos_eps: float = 0.1
  oracle_max_steps: int = 3


def default_config() -> Config:
  return Config()


def sample(key, cfg: Config) -> base.Episode:
  drag, dtex = base.ids(cfg.possible_dragged_obj), base.tex_ids(cfg.possible_dragged_obj_texture)
  angles = np.asarray(cfg.possible_angles_of_rotation, np.float32)
  if np.any(angles <= base.ROT_EPS):
    raise base.TaskError(
        f"every rotation angle must exceed 15°, got {cfg.possible_angles_of_rotation}")
  if cfg.num_distractors_obj not in (0, 1):
    raise base.TaskError(f"num_distractors_obj must be 0 or 1, got {cfg.num_distractors_obj}")
  rs = base.Stream(key)
  ai = rs.randint((), 0, len(angles))
  theta = jnp.asarray(angles)[ai]
  t, tex = pl.choice(rs, drag), pl.choice(rs, dtex)
  sc = pl.place(rs, pl.empty_scene(ee=EE), 0, t, base.sample_size(rs, t), tex, False)
  xt = pl.choice(rs, drag)
  xtex, ok_tex = pl.choice_masked(rs, dtex, jnp.asarray(dtex) != tex)
  has_x = cfg.num_distractors_obj > 0
  sc = pl.place(rs, sc, 1, xt, base.sample_size(rs, xt), xtex, False, active=has_x)
  goals = base.Goals.empty().set(0, obj=0, pos=sc.ref_xy()[0], yaw=sc.yaw[0] - theta,
                                 symmetry=jnp.asarray(base.SYMMETRY)[t])
  distractor = jnp.zeros(sc.active.shape, bool).at[1].set(has_x)
  deg = jnp.round(jnp.degrees(theta)).astype(jnp.int32)
  spec = prompts.build_spec([deg], [
      ("dragged_obj", prompts.OBJECT, prompts.object_image(t, sc.size[0], tex))])
  return base.make_episode(NAME, key, sc, goals, distractor, cfg.pos_eps, spec, params=(ai,),
                           fparams=(theta,), ok=ok_tex | (not has_x))


init_state = base.init_state
evaluate = functools.partial(base.evaluate_generic, policy="A", first_only_workspace=False,
                             distractor_when_done=False)
oracle = base.oracle_generic


def prompt(episode) -> str:
  return prompts.fill(TEMPLATE, {"angle_in_degree": int(episode.prompt.words[0])})
