"""Task 08 `novel_adj_and_noun` (spec 7.8): task 06 (`novel_adj`) with novel nouns for the target
object and the container, and 2 geometric distractors.

Slots 0-2 as task 06 (container, target, confusion object), 3-4 geometric distractors: a type from
(dragged pool ∪ base pool) minus {container type, target type}, a texture from (dragged textures ∪
base textures), a random pose without the hollow check, fixed if a base type. Distractors = [the
confusion object, the 2 geometric ones]. One goal (target -> container), Policy F, position only,
0.1, workspace test on the first pending goal only.

`prompt.words` = (adjective, flip, definition, extra type, N_d, N_b, definition order): N_d names
the target, N_b the container (two distinct `novel_names`); order 1 puts the container's definition
first.

Spawn deviation: the geometric distractors are kept at least `pos_eps` from the container's origin
and from the target (VIMA can spawn one inside a square outline or right beside the target, which
fails distractor rule 1 or 2 at the first step whatever the agent does; 7.8 quirk, 49/50 measured).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vimajax.assets import encyclopedia as enc
from vimajax.layout import MAX_OBJECTS
from vimajax.tasks import base, novel_adj, placement as pl, prompts

NAME = "novel_adj_and_noun"
EE = novel_adj.EE
NUM_GEOMETRIC = 2
RETRIES = 6  # parallel placement attempts per geometric distractor
DEFINE = "This is a {noun} {{{image}}}."
INSTRUCTION = "Put the {adv}{novel_adj} {n_d} into the {n_b}."


@dataclasses.dataclass(frozen=True)
class Config(novel_adj.Config):
  novel_names: tuple[str, ...] = ("dax", "blicket", "wug", "zup")
  num_geometric_distractors: int = NUM_GEOMETRIC  # fixed: slots 3-4
  oracle_max_steps: int = 3


def default_config() -> Config:
  return Config()


def sample(key, cfg: Config) -> base.Episode:
  if cfg.num_geometric_distractors != NUM_GEOMETRIC:
    raise base.TaskError(f"num_geometric_distractors must be {NUM_GEOMETRIC}, got "
                         f"{cfg.num_geometric_distractors}")
  if len(cfg.novel_names) < 2:
    raise base.TaskError(f"{NAME} needs >= 2 novel names, got {cfg.novel_names}")
  rs = base.Stream(key)
  p = novel_adj.sample_parts(rs, cfg)
  sc = p["scene"]
  nouns = pl.choice_distinct(rs, jnp.arange(len(cfg.novel_names)), 2)
  order = rs.bernoulli(0.5)

  drag, bas = base.ids(cfg.possible_dragged_obj), base.ids(cfg.possible_base_obj)
  types = jnp.asarray(np.concatenate([drag, bas]))
  texs = np.concatenate([base.tex_ids(cfg.possible_dragged_obj_texture),
                         base.tex_ids(cfg.possible_base_obj_texture)])
  allowed_t = (types != sc.obj_type[0]) & (types != sc.obj_type[1])
  eps = jnp.float32(cfg.pos_eps)
  keep = (jnp.arange(MAX_OBJECTS) <= 1)  # container origin and target

  def far(xy):
    d = jnp.linalg.norm(xy[:, None, :] - sc.ref_xy()[None, :, :], axis=-1)  # [K, S]
    return jnp.all((d >= eps) | ~keep, -1)

  ok = jnp.asarray(True)
  for i in range(NUM_GEOMETRIC):
    # VIMA redraws (type, texture, pose) on a failed placement (up to 2 + 10 tries in all):
    # RETRIES independent attempts in parallel, the first that fits is kept.
    def attempt(k, sc=sc, i=i):
      r = base.Stream(k, 1024)
      t, _ = pl.choice_masked(r, types, allowed_t)
      x = pl.choice(r, texs)
      fixed = ~jnp.asarray(base.MOVABLE)[t]
      return pl.place(r, sc, 3 + i, t, base.sample_size(r, t), x, fixed, candidate_ok=far)

    keys = jax.random.split(jax.random.fold_in(key, 1000 + i), RETRIES)
    tries = jax.vmap(attempt)(keys)
    j = jnp.argmax(tries.ok)
    sc = jax.tree.map(lambda x: x[j], tries)
    ok = ok & jnp.any(allowed_t)
  distractor = (jnp.arange(MAX_OBJECTS) >= 2) & (jnp.arange(MAX_OBJECTS) < 3 + NUM_GEOMETRIC)
  spec = prompts.build_spec(p["words"] + [nouns[0], nouns[1], order], p["entries"])
  return base.make_episode(NAME, key, sc, p["goals"], distractor, cfg.pos_eps, spec,
                           fparams=(p["s_short"],), ok=ok)


init_state = base.init_state
evaluate = novel_adj.evaluate
oracle = base.oracle_generic


def template(n_d: str, n_b: str, container_first: bool) -> str:
  """The task 08 template with the novel words written in (image placeholders kept)."""
  defs = [DEFINE.format(noun=n_d, image="dragged_obj"), DEFINE.format(noun=n_b, image="base_obj")]
  if container_first:
    defs = defs[::-1]
  return " ".join(defs + [novel_adj.DEMOS, INSTRUCTION.replace("{n_d}", n_d).replace("{n_b}", n_b)])


def prompt(episode, cfg: Config | None = None) -> str:
  """Host-side prompt string of one episode."""
  cfg = cfg or default_config()
  w = np.asarray(episode.prompt.words)
  tpl = template(cfg.novel_names[int(w[4])], cfg.novel_names[int(w[5])], bool(w[6]))
  return prompts.fill(tpl, {"novel_adj": cfg.novel_adjectives[int(w[0])],
                            "adv": "less " if int(w[1]) else ""})
