"""Task 06 `novel_adj` (spec §7.6): a novel adjective defined by three image pairs.

The definition d (`DEFINITIONS`, uniform) fixes the "blicker" attribute: a height scaling
(1, 1, s_short) or (1, 1, s_short + 2) with s_short ~ U(0.3, 0.4), or the light / dark variant of a
texture. Demo pair i: a dragged type, size and texture with the blicker / less-blicker attribute
(object images only). Workspace slots: 0 container (fixed), 1 target (the target type with the
blicker attribute, or the less-blicker one when `adv` = "less "), 2 confusion object (same type and
underlying texture, opposite attribute; the distractor). One goal (target -> container), Policy F,
position only, `pos_eps` 0.1. `prompt.words` = (adjective index, flip, definition, extra type);
`fparams` = (s_short,). Task 08 builds on `sample_parts`.
"""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

from vimajax.assets import encyclopedia as enc
from vimajax.layout import MAX_OBJECTS, SUCTION
from vimajax.tasks import base, placement as pl, prompts
from vimajax.tasks import visual_manipulation as vm

NAME = "novel_adj"
EE = SUCTION
N_SUPPORTS = 3
DEFINITIONS = ("shorter", "taller", "lighter color", "darker color")
DEMOS = " ".join(f"{{demo_blicker_obj_{i}}} is {{novel_adj}} than {{demo_less_blicker_obj_{i}}}."
                 for i in range(1, N_SUPPORTS + 1))
INSTRUCTION = "Put the {adv}{novel_adj} {dragged_obj} into the {base_obj}."
TEMPLATE = DEMOS + " " + INSTRUCTION


@dataclasses.dataclass(frozen=True)
class Config:
  possible_dragged_obj: tuple[str, ...] = enc.D18
  possible_base_obj: tuple[str, ...] = enc.B6
  possible_dragged_obj_texture: tuple[str, ...] = enc.T66
  possible_base_obj_texture: tuple[str, ...] = enc.T25
  novel_adjectives: tuple[str, ...] = ("daxer", "blicker", "modier", "kobar")
  pos_eps: float = 0.1
  oracle_max_steps: int = 3


def default_config() -> Config:
  return Config()


def attribute(d, s_short, tex, blicker):
  """(scaling [3], texture) of the blicker (or, if `blicker` is False, less-blicker) attribute of
  definition d applied to a texture `tex`; all arguments may be traced."""
  z_blick = jnp.where(d == 0, s_short, s_short + 2.0)
  z_less = jnp.where(d == 0, s_short + 2.0, s_short)
  z = jnp.where(blicker, z_blick, z_less)
  height = d < 2
  scaling = jnp.where(height, jnp.stack([1.0, 1.0, z]), jnp.ones(3))
  light, dark = jnp.asarray(base.LIGHT_OF)[tex], jnp.asarray(base.DARK_OF)[tex]
  want_light = (d == 2) == blicker
  return scaling, jnp.where(height, tex, jnp.where(want_light, light, dark))


def sample_parts(rs: base.Stream, cfg):
  """Container, target and confusion object plus the 8 prompt images. Returns a dict: scene,
  goals, distractor, words (list), entries (prompt entries), s_short."""
  drag, bas = base.ids(cfg.possible_dragged_obj), base.ids(cfg.possible_base_obj)
  dtex, btex = base.tex_ids(cfg.possible_dragged_obj_texture), base.tex_ids(
      cfg.possible_base_obj_texture)
  if len(drag) < 2:
    raise base.TaskError(f"{NAME} needs >= 2 dragged types, got {cfg.possible_dragged_obj}")
  adj = rs.randint((), 0, len(cfg.novel_adjectives))
  flip = rs.bernoulli(0.5)  # adv = "less "
  d = rs.randint((), 0, len(DEFINITIONS))
  s_short = rs.uniform((), 0.3, 0.4)
  entries = []
  for i in range(1, N_SUPPORTS + 1):
    t, tex = pl.choice(rs, drag), pl.choice(rs, dtex)
    sz = base.sample_size(rs, t)
    for name, blick in ((f"demo_blicker_obj_{i}", True), (f"demo_less_blicker_obj_{i}", False)):
      scaling, x = attribute(d, s_short, tex, blick)
      entries.append((name, prompts.OBJECT,
                      prompts.object_image(t, base.geometry_size(t, sz, scaling), x)))
  ct, ctex = pl.choice(rs, bas), pl.choice(rs, btex)
  sc = pl.place(rs, pl.empty_scene(ee=EE), 0, ct, base.sample_size(rs, ct), ctex, True)
  types = pl.choice_distinct(rs, drag, 2)
  tt, extra = types[0], types[1]
  tex = pl.choice(rs, dtex)
  sz = base.sample_size(rs, tt)
  for slot, blick in ((1, ~flip), (2, flip)):
    scaling, x = attribute(d, s_short, tex, blick)
    ssz = sz * scaling
    sc = pl.place(rs, sc, slot, tt, sz, x, False, scaling=scaling,
                  candidate_ok=pl.hollow_rule(sc, ssz))
  entries.append(("dragged_obj", prompts.OBJECT,
                  prompts.object_image(tt, base.geometry_size(tt, sz), tex, gray=True)))
  entries.append(("base_obj", prompts.OBJECT,
                  prompts.object_image(ct, sc.size[0], ctex, gray=True)))
  goals = base.Goals.empty().set(0, obj=1, pos=sc.ref_xy()[0], yaw=sc.yaw[0])
  distractor = jnp.arange(MAX_OBJECTS) == 2
  return dict(scene=sc, goals=goals, distractor=distractor, words=[adj, flip, d, extra],
              entries=entries, s_short=s_short)


def sample(key, cfg: Config) -> base.Episode:
  p = sample_parts(base.Stream(key), cfg)
  spec = prompts.build_spec(p["words"], p["entries"])
  return base.make_episode(NAME, key, p["scene"], p["goals"], p["distractor"], cfg.pos_eps, spec,
                           fparams=(p["s_short"],))


init_state = base.init_state
evaluate = vm.evaluate
oracle = base.oracle_generic


def prompt(episode, cfg: Config | None = None) -> str:
  cfg = cfg or default_config()
  w = episode.prompt.words
  return prompts.fill(TEMPLATE, {"novel_adj": cfg.novel_adjectives[int(w[0])],
                                 "adv": "less " if int(w[1]) else ""})
