"""Task 17 `pick_in_order_then_restore` (spec 7.17): put the object into target container 1, then
target container 2, then back into its original container.

Six container slots x in {0.375, 0.625} x y in {-0.25, 0, 0.25}, shuffled; all six containers share
one type and one sampled size, with six distinct textures, zero yaw. Slots: 0 the original
container, 1-2 the target containers, 3-5 empty containers (no distractor *objects*), 6 the object.
Goals [obj -> target 1], [obj -> target 2], [obj -> original]; Policy F, position only, 0.05.

Spawn height. VIMA spawns the object at 2 x its height above a bowl or pallet and at 0.5 x its
height otherwise (hovering). Here the object rests on the container's top (bowl, pallet) or on the
table (other containers): the same "starts inside its container" meaning without the hover.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vimajax.assets import encyclopedia as enc
from vimajax.layout import MAX_OBJECTS, SUCTION
from vimajax.tasks import base, placement as pl, prompts
from vimajax.tasks.manipulate_old_neighbor import put_ref

NAME = "pick_in_order_then_restore"
EE = SUCTION
TEMPLATE = ("Put {dragged_obj} into {base_obj_1} then {base_obj_2}. "
            "Finally restore it into its original container.")
NUM_TARGETS = 2  # easy
NUM_CONTAINERS = 6
OBJ = NUM_CONTAINERS  # slot of the object
SLOT_XY = np.array([[x, y] for x in (0.375, 0.625) for y in (-0.25, 0.0, 0.25)], np.float32)
RAISED = base.ids(("bowl", "pallet"))


@dataclasses.dataclass(frozen=True)
class Config:
  possible_dragged_obj: tuple[str, ...] = enc.D18
  possible_base_obj: tuple[str, ...] = enc.B5
  possible_dragged_obj_texture: tuple[str, ...] = enc.T24
  possible_base_obj_texture: tuple[str, ...] = enc.T25
  pos_eps: float = 0.05
  oracle_max_steps: int = 4  # num_target_base_obj + 2


def default_config() -> Config:
  return Config()


def sample(key, cfg: Config) -> base.Episode:
  drag, bas = base.ids(cfg.possible_dragged_obj), base.ids(cfg.possible_base_obj)
  dtex, btex = base.tex_ids(cfg.possible_dragged_obj_texture), base.tex_ids(
      cfg.possible_base_obj_texture)
  if len(btex) < NUM_CONTAINERS:
    raise base.TaskError(f"{NAME} needs >= {NUM_CONTAINERS} base textures, got {len(btex)}")
  rs = base.Stream(key)
  order = jnp.argsort(rs.uniform((NUM_CONTAINERS,)))  # container i -> grid slot order[i]
  ct = pl.choice(rs, bas)
  csz = base.sample_size(rs, ct)
  ctex = pl.choice_distinct(rs, btex, NUM_CONTAINERS)
  sc = pl.empty_scene(ee=EE)
  for i in range(NUM_CONTAINERS):
    sc = put_ref(sc, i, ct, csz, ctex[i], True, jnp.asarray(SLOT_XY)[order[i]])
  ot, otex = pl.choice(rs, drag), pl.choice(rs, dtex)
  osz = base.sample_size(rs, ot)
  oh = base.geometry_size(ot, osz)[2]
  floor = jnp.where(pl.isin(ct, RAISED), sc.size[0, 2], 0.0)
  cref = sc.ref_xy()
  sc = put_ref(sc, OBJ, ot, osz, otex, False, cref[0], z=floor + oh / 2)

  goals = base.Goals.empty()
  for g, c in enumerate((1, 2, 0)):
    goals = goals.set(g, obj=OBJ, pos=cref[c], yaw=sc.yaw[c])
  spec = prompts.build_spec([], [
      ("dragged_obj", prompts.OBJECT, prompts.object_image(ot, sc.size[OBJ], otex)),
      ("base_obj_1", prompts.OBJECT, prompts.object_image(ct, sc.size[1], sc.texture[1])),
      ("base_obj_2", prompts.OBJECT, prompts.object_image(ct, sc.size[2], sc.texture[2])),
  ])
  return base.make_episode(NAME, key, sc, goals, jnp.zeros((MAX_OBJECTS,), bool), cfg.pos_eps,
                           spec)


init_state = base.init_state


def evaluate(episode, state, obj_pos, obj_quat, include_oracle_goals=False):
  """Policy F update, then (7.17): order check -> distractor check -> success -> workspace.

  Order check: with "at original" = the object matches its original container (the restore goal),
  every pending goal after the first pending one, except the restore goal while at original, must
  not be met yet; a met one (e.g. target 2 before target 1) -> failure.
  """
  g = episode.goals
  ref, yaw = base.object_ref(episode, obj_pos, obj_quat)
  matched = base.goal_matches(episode, ref, yaw)
  tested = base.testable(state, g, include_oracle_goals)
  state = base.update_policy_f(state, g, matched, tested)
  state = state.replace(num_steps=state.num_steps + 1)
  pending = state.remaining
  last = NUM_TARGETS  # the restore goal
  idx = jnp.arange(pending.shape[0])
  after_first = pending & (idx > jnp.argmax(pending))
  at_original = matched[last]
  early = after_first & ~((idx == last) & at_original) & matched
  order_fail = jnp.any(early)
  violation = base.distractor_violation(episode, ref, yaw)
  done = ~jnp.any(pending)
  failure = order_fail | violation
  success = done & ~failure
  out = base.pending_out_of_workspace(episode, pending, ref, first_only=False)
  return state, success, failure | (~success & out)


oracle = base.oracle_generic


def prompt(episode) -> str:
  """Host-side prompt string (no text placeholders)."""
  return TEMPLATE
