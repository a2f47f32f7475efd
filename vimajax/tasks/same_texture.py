"""Task 14 `same_texture` (spec 7.14): put every object sharing the container's texture into it.

Slots: 0 container (fixed), 1-2 targets (rigid), 3 distractor (rigid). Two goals (target ->
container reference point), Policy A, position only. Task 15 (`same_shape`) reuses `sample_scene`
with `by="profile"`.

Tolerance. VIMA sets `pos_eps` to 0.0875 the first time a bowl container is sampled and never
restores 0.125 for later episodes of the same env instance (7.14 quirk). Episodes here are
independent pure samples, so the bowl tolerance is applied **per episode**: 0.0875 when this
episode's container is a bowl, else 0.125. This deliberately deviates from the sticky behaviour.

Spawn deviation. The distractor is also kept at least `pos_eps` from both targets: VIMA's
distractor rule 2 compares every goal object (pending ones too) with the distractor, so a spawn
closer than `pos_eps` fails at the first step whatever the agent does (rare in VIMA as well).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from vimajax.assets import encyclopedia as enc
from vimajax.layout import MAX_OBJECTS, SUCTION
from vimajax.tasks import base, placement as pl, prompts

NAME = "same_texture"
EE = SUCTION
TEMPLATE = "Put all objects with the same texture as {base_obj} into it."
BOWL = enc.object_index("bowl")
NUM_TARGETS = 2  # easy


@dataclasses.dataclass(frozen=True)
class Config:
  possible_dragged_obj: tuple[str, ...] = enc.D19S  # shorter block instead of block
  possible_base_obj: tuple[str, ...] = enc.B6_SAME_TEXTURE
  possible_dragged_obj_texture: tuple[str, ...] = enc.T24
  possible_base_obj_texture: tuple[str, ...] = enc.T25
  pos_eps: float = 0.125
  bowl_pos_eps: float = 1.75 * 0.05  # 0.0875, per episode (see module docstring)
  oracle_max_steps: int = 4  # num_dragged_obj + 2


def default_config() -> Config:
  return Config()


def _check(cfg, by: str):
  if by not in ("texture", "profile"):
    raise base.TaskError(f"unknown rule {by!r}; valid: texture, profile")
  drag = base.ids(cfg.possible_dragged_obj)
  if by == "profile":
    sq = base.PROFILE[drag] == enc.PROFILE_SQUARE
    if not (sq.any() and (~sq).any()):
      raise base.TaskError("same_shape needs at least one square-like and one non-square-like "
                           f"dragged object, got {cfg.possible_dragged_obj}")
  return drag


def sample_scene(key, cfg, by: str = "texture"):
  """Container, 2 targets and 1 distractor (7.14 / 7.15). Returns (scene, goals, distractor)."""
  drag = _check(cfg, by)
  bas = base.ids(cfg.possible_base_obj)
  dtex, btex = base.tex_ids(cfg.possible_dragged_obj_texture), base.tex_ids(
      cfg.possible_base_obj_texture)
  rs = base.Stream(key)
  ctex = pl.choice(rs, btex)
  ct = pl.choice(rs, bas)
  sc = pl.place(rs, pl.empty_scene(ee=EE), 0, ct, base.sample_size(rs, ct), ctex, True)
  slot0 = jnp.arange(MAX_OBJECTS) == 0
  cref = sc.ref_xy()

  prof = jnp.asarray(base.PROFILE)[jnp.asarray(drag)]
  same = prof == jnp.asarray(base.PROFILE)[ct]
  ok = jnp.asarray(True)
  tgt_tex = []
  for i in range(NUM_TARGETS):
    kt = kx = ksz = kp = rs
    if by == "texture":
      t, tx = pl.choice(kt, drag), ctex
    else:
      t, ok_t = pl.choice_masked(kt, drag, same)
      tx = pl.choice(kx, dtex)
      ok = ok & ok_t
    tgt_tex.append(tx)
    sz = base.sample_size(ksz, t)
    rule = lambda xy, sz=sz: pl.apart_ok(xy, sz, cref, sc.sample_size, slot0)
    sc = pl.place(kp, sc, 1 + i, t, sz, tx, False, candidate_ok=rule)

  kt = kx = ksz = kp = rs
  if by == "texture":
    xt = pl.choice(kt, drag)
  else:
    xt, ok_x = pl.choice_masked(kt, drag, ~same)
    ok = ok & ok_x
  tex_ok = ~pl.isin(jnp.asarray(dtex), jnp.stack(tgt_tex))
  xx, ok_tex = pl.choice_masked(kx, dtex, tex_ok)
  xsz = base.sample_size(ksz, xt)
  eps = episode_pos_eps(cfg, ct)
  tgt = (jnp.arange(MAX_OBJECTS) >= 1) & (jnp.arange(MAX_OBJECTS) <= NUM_TARGETS)

  def rule(xy):
    far = jnp.linalg.norm(xy[:, None, :] - sc.ref_xy()[None, :, :], axis=-1) >= eps  # [K, S]
    return pl.apart_ok(xy, xsz, cref, sc.sample_size, slot0) & jnp.all(far | ~tgt, -1)

  sc = pl.place(kp, sc, 1 + NUM_TARGETS, xt, xsz, xx, False, candidate_ok=rule)
  sc = sc.replace(ok=sc.ok & ok & ok_tex)

  goals = base.Goals.empty()
  for i in range(NUM_TARGETS):
    goals = goals.set(i, obj=1 + i, pos=cref[0], yaw=sc.yaw[0])
  distractor = jnp.zeros((MAX_OBJECTS,), bool).at[1 + NUM_TARGETS].set(True)
  return sc, goals, distractor


def episode_pos_eps(cfg, container_type):
  """This episode's tolerance: `bowl_pos_eps` for a bowl container, else `pos_eps`."""
  return jnp.where(container_type == BOWL, cfg.bowl_pos_eps, cfg.pos_eps)


def sample_with(key, cfg, name: str, by: str) -> base.Episode:
  sc, goals, distractor = sample_scene(key, cfg, by)
  eps = episode_pos_eps(cfg, sc.obj_type[0])
  spec = prompts.build_spec([], [
      ("base_obj", prompts.OBJECT, prompts.object_image(sc.obj_type[0], sc.size[0], sc.texture[0]))])
  return base.make_episode(name, key, sc, goals, distractor, eps, spec)


def sample(key, cfg: Config) -> base.Episode:
  return sample_with(key, cfg, NAME, "texture")


init_state = base.init_state
evaluate = functools.partial(base.evaluate_generic, policy="A", first_only_workspace=False,
                             distractor_when_done=False)
oracle = base.oracle_generic


def prompt(episode) -> str:
  """Host-side prompt string (no text placeholders)."""
  return TEMPLATE
