"""Task 07 `novel_noun` (spec §7.7): task 01 with the objects named by novel nouns.

Scene, goals, success and oracle are task 01's (`visual_manipulation.sample_scene`), except that
the distractor never shares the container's or the dragged object's type, and both prompt images
are neutral grey. `prompt.words` = (noun of the dragged object, noun of the container, order) with
nouns indexing `Config.novel_names`; order 1 puts the container's definition first.
"""
from __future__ import annotations

import dataclasses

from vimajax.assets import encyclopedia as enc
from vimajax.layout import SUCTION
from vimajax.tasks import base, placement as pl, prompts
from vimajax.tasks import visual_manipulation as vm

NAME = "novel_noun"
EE = SUCTION
DEF_DRAGGED = "This is a {N1} {dragged_obj_1}."
DEF_BASE = "This is a {N2} {base_obj}."
INSTRUCTION = "Put a {N1} into a {N2}."


@dataclasses.dataclass(frozen=True)
class Config:
  possible_dragged_obj: tuple[str, ...] = enc.D19
  possible_base_obj: tuple[str, ...] = enc.B6
  possible_dragged_obj_texture: tuple[str, ...] = enc.T24
  possible_base_obj_texture: tuple[str, ...] = enc.T25
  novel_names: tuple[str, ...] = ("dax", "blicket", "wug", "zup")
  num_distractors_obj: int = 1
  pos_eps: float = 0.1
  oracle_max_steps: int = 3


def default_config() -> Config:
  return Config()


def sample(key, cfg: Config) -> base.Episode:
  if len(cfg.novel_names) < 2:
    raise base.TaskError(f"{NAME} needs >= 2 novel names, got {cfg.novel_names}")
  rs = base.Stream(key)
  sc, goals, distractor = vm.sample_scene(rs, cfg, exclude_distractor_by_geometry=True)
  nouns = pl.choice_distinct(rs, list(range(len(cfg.novel_names))), 2)
  order = rs.bernoulli(0.5)
  spec = prompts.build_spec([nouns[0], nouns[1], order], [
      ("dragged_obj_1", prompts.OBJECT, prompts.object_image(sc.obj_type[1], sc.size[1],
                                                             sc.texture[1], gray=True)),
      ("base_obj", prompts.OBJECT, prompts.object_image(sc.obj_type[0], sc.size[0], sc.texture[0],
                                                        gray=True)),
  ])
  return base.make_episode(NAME, key, sc, goals, distractor, cfg.pos_eps, spec)


init_state = base.init_state
evaluate = vm.evaluate
oracle = base.oracle_generic


def prompt(episode, cfg: Config | None = None) -> str:
  """Host-side prompt string (novel words from `cfg.novel_names`, default config if None)."""
  cfg = cfg or default_config()
  w = episode.prompt.words
  text = {"N1": cfg.novel_names[int(w[0])], "N2": cfg.novel_names[int(w[1])]}
  defs = [DEF_DRAGGED, DEF_BASE][::-1 if int(w[2]) else 1]
  return prompts.fill(" ".join(defs + [INSTRUCTION]), text)
