"""Task 02 `scene_understanding` (spec §7.2): put the object of the named texture (its shape shown
in a scene image) into the container of the named texture.

Slots: containers 0..nb-1 (fixed, base texture), dragged nb..nb+nd-1 (distinct types, dragged
texture), then workspace distractors (coin: dragged-kind = another dragged type in the dragged
texture, rigid; base-kind = a container type in another texture, fixed). One goal per (dragged,
container) pair in shuffled order; Policy A, position only, `pos_eps` 0.1; an object that reached
one container has its sibling goals removed ("any container with that texture").
`params` = (nb, nd); `prompt.words` = (dragged texture, base texture).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from vimajax.assets import encyclopedia as enc
from vimajax.layout import MAX_OBJECTS, SUCTION
from vimajax.tasks import base, placement as pl, prompts

NAME = "scene_understanding"
EE = SUCTION
TEMPLATE = "Put the {dragged_texture} object in {scene} into the {base_texture} object."


@dataclasses.dataclass(frozen=True)
class Config:
  possible_dragged_obj: tuple[str, ...] = enc.D19
  possible_base_obj: tuple[str, ...] = enc.B6_SCENE_UNDERSTANDING
  possible_dragged_obj_texture: tuple[str, ...] = enc.T24
  possible_base_obj_texture: tuple[str, ...] = enc.T25
  num_dragged_obj: int = 1  # <= num_base_obj; all counts <= 3
  num_base_obj: int = 1
  num_distractor_in_scene: int = 1  # >= 1
  num_distractor_in_workspace: int = 1  # >= 1
  pos_eps: float = 0.1
  oracle_max_steps: int = 3  # num_dragged_obj + 2 (not an argument in VIMA)


def default_config() -> Config:
  return Config()


def _check(cfg: Config):
  nd, nb, ns, nw = (cfg.num_dragged_obj, cfg.num_base_obj, cfg.num_distractor_in_scene,
                    cfg.num_distractor_in_workspace)
  if not (1 <= nd <= nb <= 3 and 1 <= ns <= 3 and 1 <= nw <= 3):
    raise base.TaskError(f"{NAME}: need 1 <= num_dragged_obj <= num_base_obj <= 3 and 1..3 "
                         f"distractors; got {nd}, {nb}, {ns}, {nw}")
  if nb + nd + nw > MAX_OBJECTS or nd * nb > base.MAX_GOALS or nd + ns > MAX_OBJECTS:
    raise base.TaskError(f"{NAME}: {nb} + {nd} + {nw} objects exceed {MAX_OBJECTS} slots")
  if nd > len(cfg.possible_dragged_obj) - 1 or nb > len(cfg.possible_base_obj):
    raise base.TaskError(f"{NAME}: pools too small for {nd} dragged / {nb} base types")


def sample(key, cfg: Config) -> base.Episode:
  _check(cfg)
  nd, nb, nw = cfg.num_dragged_obj, cfg.num_base_obj, cfg.num_distractor_in_workspace
  drag, bas = base.ids(cfg.possible_dragged_obj), base.ids(cfg.possible_base_obj)
  dtex, btex = base.tex_ids(cfg.possible_dragged_obj_texture), base.tex_ids(
      cfg.possible_base_obj_texture)
  rs = base.Stream(key)
  # Redrawing both textures until they differ = a uniform pair with dragged != base.
  dx, bx, ok_tex = pl.choice_pair(rs, dtex, btex, jnp.asarray(dtex)[:, None] != jnp.asarray(btex))
  sc = pl.empty_scene(ee=EE)
  ctypes = pl.choice_distinct(rs, bas, nb)
  for i in range(nb):
    sc = pl.place(rs, sc, i, ctypes[i], base.sample_size(rs, ctypes[i]), bx, True)
  dtypes = pl.choice_distinct(rs, drag, nd)
  dsizes = []
  for j in range(nd):
    sz = base.sample_size(rs, dtypes[j])
    dsizes.append(sz)
    sc = pl.place(rs, sc, nb + j, dtypes[j], sz, dx, False, candidate_ok=pl.hollow_rule(sc, sz))
  slots = jnp.arange(MAX_OBJECTS)
  is_container = slots < nb
  is_dragged = (slots >= nb) & (slots < nb + nd)
  all_tex = jnp.concatenate([jnp.asarray(dtex), jnp.asarray(btex)])
  ok = ok_tex
  for w in range(nw):
    s = nb + nd + w
    dragged_kind = rs.uniform() < 0.5
    t_d, ok_d = pl.choice_masked(rs, drag, ~pl.isin(jnp.asarray(drag), dtypes))
    t_b = ctypes[rs.randint((), 0, nb)]
    x_b, ok_b = pl.choice_masked(rs, all_tex, all_tex != bx)
    t = jnp.where(dragged_kind, t_d, t_b)
    x = jnp.where(dragged_kind, dx, x_b)
    sz = base.sample_size(rs, t)
    ref = sc.ref_xy()
    hollow_t = jnp.asarray(base.HOLLOW)[t]
    rule = pl.both(pl.hollow_rule(sc, sz, mask=is_container & dragged_kind),
                   lambda xy: pl.apart_ok(xy, sz, ref, sc.sample_size, is_dragged & hollow_t))
    sc = pl.place(rs, sc, s, t, sz, x, ~dragged_kind, candidate_ok=rule)
    ok = ok & jnp.where(dragged_kind, ok_d, ok_b)

  # Goals: every (dragged, container) pair, shuffled.
  pairs = [(nb + j, i) for j in range(nd) for i in range(nb)]
  perm = jnp.argsort(rs.gumbel((len(pairs),)))
  pobj = jnp.asarray([p[0] for p in pairs], jnp.int32)[perm]
  pcon = jnp.asarray([p[1] for p in pairs], jnp.int32)[perm]
  goals = base.Goals.empty()
  ref = sc.ref_xy()
  for g in range(len(pairs)):
    goals = goals.set(g, obj=pobj[g], pos=ref[pcon[g]], yaw=sc.yaw[pcon[g]])
  distractor = slots >= nb + nd

  # Scene image: the dragged types (own sizes, dragged texture) at new random poses, plus scene
  # distractors (any type, any texture but the dragged one); no container.
  img = pl.empty_scene(ee=EE)
  for j in range(nd):
    img = pl.place(rs, img, j, dtypes[j], dsizes[j], dx, False)
  all_types = jnp.concatenate([jnp.asarray(drag), jnp.asarray(bas)])
  for k in range(cfg.num_distractor_in_scene):
    t = pl.choice(rs, all_types)
    x, ok_x = pl.choice_masked(rs, all_tex, all_tex != dx)
    img = pl.place(rs, img, nd + k, t, base.sample_size(rs, t), x, ~jnp.asarray(base.MOVABLE)[t])
    ok = ok & ok_x
  spec = prompts.build_spec([dx, bx], [("scene", prompts.SCENE, img.layout())])
  return base.make_episode(NAME, key, sc, goals, distractor, cfg.pos_eps, spec, params=(nb, nd),
                           ok=ok & img.ok)


init_state = base.init_state


def evaluate(episode: base.Episode, state: base.TaskState, obj_pos, obj_quat, include_oracle_goals):
  state, success, failure = base.evaluate_generic(
      episode, state, obj_pos, obj_quat, include_oracle_goals, policy="A",
      first_only_workspace=False, distractor_when_done=False)
  # Sibling rule: once an object has fewer than nb pending goals it reached a container, so its
  # other goals go too. Re-derive success/failure with the pruned goal list.
  nb = episode.params[0]
  g = episode.goals
  same = g.obj[:, None] == g.obj[None, :]
  pending = jnp.sum(same & state.remaining[None, :], -1)  # [G] pending goals of each goal's object
  drop = state.remaining & (pending <= nb - 1)
  state = state.replace(remaining=state.remaining & ~drop,
                        n_removed=state.n_removed + jnp.sum(drop).astype(jnp.int32))
  ref, _ = base.object_ref(episode, obj_pos, obj_quat)
  yaw = base.yaw_of_quat(obj_quat)
  violation = base.distractor_violation(episode, ref, yaw)
  done = ~jnp.any(state.remaining & ~g.oracle_only)
  success = done & ~violation
  out = base.pending_out_of_workspace(episode, state.remaining & ~g.oracle_only, ref, False)
  return state, success, violation | (~success & out)


oracle = base.oracle_generic


def prompt(episode) -> str:
  w = episode.prompt.words
  return prompts.fill(TEMPLATE, {"dragged_texture": prompts.texture_name(w[0]),
                                 "base_texture": prompts.texture_name(w[1])})
