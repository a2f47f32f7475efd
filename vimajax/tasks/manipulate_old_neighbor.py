"""Task 16 `manipulate_old_neighbor` (spec 7.16): put the pictured object into the container, then
the object that was previously at its {direction}.

A 3 x 2 grid of cells (r, c) at x = 0.25 + 0.125 (r + 1), y = -0.5 + 0.25 (c + 1) holds 5 objects
(one cell empty); the container sits at (0.5, 0.25). North = r - 1 (toward the robot), south =
r + 1, west = c - 1, east = c + 1 (0.1).

Slots: 0 container (fixed), 1-5 the objects of the non-empty cells in row-major order (zero yaw).
Goals [target -> container], [neighbour -> container]; Policy A, position only, 0.1. The other 3
objects are the distractors. `params` = (target cell, direction, empty cell, target slot,
neighbour slot); `prompt.words[0]` = direction.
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

NAME = "manipulate_old_neighbor"
EE = SUCTION
TEMPLATE = ("First put {dragged_obj} into {base_obj} then put the object that was previously at "
            "its {direction} into the same {base_obj}.")
DIRECTIONS = ("north", "south", "west", "east")
D_ROW = np.array([-1, 1, 0, 0], np.int32)
D_COL = np.array([0, 0, -1, 1], np.int32)
ROWS, COLS = 3, 2  # easy
CELL_XY = np.array([[0.25 + 0.125 * (r + 1), -0.5 + 0.25 * (c + 1)] for r in range(ROWS)
                    for c in range(COLS)], np.float32)  # [6, 2] row-major
CONTAINER_XY = (0.5, 0.25)


@dataclasses.dataclass(frozen=True)
class Config:
  possible_dragged_obj: tuple[str, ...] = enc.D19
  possible_base_obj: tuple[str, ...] = enc.B6
  possible_dragged_obj_texture: tuple[str, ...] = enc.T24
  possible_base_obj_texture: tuple[str, ...] = enc.T25
  pos_eps: float = 0.1
  oracle_max_steps: int = 4


def default_config() -> Config:
  return Config()


def put_ref(sc, slot, obj_type, sampled, texture, fixed, ref, yaw=0.0, z=None):
  """Put an object so that its VIMA reference point lands on `ref` [2]."""
  centre = jnp.asarray(ref, jnp.float32) - base.rot2(jnp.float32(yaw),
                                                     jnp.asarray(base.ORIGIN)[obj_type][:2])
  return pl.put(sc, slot, obj_type, sampled, texture, fixed, centre, yaw, z=z)


def sample(key, cfg: Config) -> base.Episode:
  drag, bas = base.ids(cfg.possible_dragged_obj), base.ids(cfg.possible_base_obj)
  dtex, btex = base.tex_ids(cfg.possible_dragged_obj_texture), base.tex_ids(
      cfg.possible_base_obj_texture)
  if len(drag) * len(dtex) < ROWS * COLS:
    raise base.TaskError("manipulate_old_neighbor needs at least 6 (type, texture) pairs")
  rs = base.Stream(key)
  ncell = ROWS * COLS
  target = rs.randint((), 0, ncell)
  r, c = target // COLS, target % COLS
  nr, nc = r + jnp.asarray(D_ROW), c + jnp.asarray(D_COL)
  valid_dir = (nr >= 0) & (nr < ROWS) & (nc >= 0) & (nc < COLS)
  direction, _ = pl.choice_masked(rs, jnp.arange(4), valid_dir)
  neighbour = nr[direction] * COLS + nc[direction]
  cells = jnp.arange(ncell)
  empty, _ = pl.choice_masked(rs, cells, (cells != target) & (cells != neighbour))

  # Six distinct (type, texture) pairs, assigned to the cells in row-major order.
  _, flat = jax.lax.top_k(rs.gumbel((len(drag) * len(dtex),)), ncell)
  types = jnp.asarray(drag)[flat // len(dtex)]
  texs = jnp.asarray(dtex)[flat % len(dtex)]
  sizes = jnp.stack([base.sample_size(rs, types[c]) for c in range(ncell)])

  sc = pl.empty_scene(ee=EE)
  ct, ctex = pl.choice(rs, bas), pl.choice(rs, btex)
  sc = put_ref(sc, 0, ct, base.sample_size(rs, ct), ctex, True, jnp.asarray(CONTAINER_XY))
  filled = cells != empty
  slot_of_cell = jnp.where(filled, jnp.cumsum(filled), -1)  # [6] slot 1.. in row-major order
  for cell in range(ncell):  # put accepts a traced slot index
    new = put_ref(sc, jnp.maximum(slot_of_cell[cell], 1), types[cell], sizes[cell], texs[cell],
                  False, jnp.asarray(CELL_XY)[cell])
    sc = jax.tree.map(lambda n, o: jnp.where(cell == empty, o, n), new, sc)
  ts, ns = slot_of_cell[target], slot_of_cell[neighbour]
  cref = sc.ref_xy()[0]
  goals = base.Goals.empty().set(0, obj=ts, pos=cref, yaw=sc.yaw[0]).set(
      1, obj=ns, pos=cref, yaw=sc.yaw[0])
  idx = jnp.arange(MAX_OBJECTS)
  distractor = (idx >= 1) & (idx <= 5) & (idx != ts) & (idx != ns)
  spec = prompts.build_spec([direction], [
      ("dragged_obj", prompts.OBJECT, prompts.object_image(sc.obj_type[ts], sc.size[ts],
                                                           sc.texture[ts])),
      ("base_obj", prompts.OBJECT, prompts.object_image(sc.obj_type[0], sc.size[0], sc.texture[0])),
  ])
  return base.make_episode(NAME, key, sc, goals, distractor, cfg.pos_eps, spec,
                           params=(target, direction, empty, ts, ns))


init_state = base.init_state
_generic = functools.partial(base.evaluate_generic, policy="A", first_only_workspace=False,
                             distractor_when_done=False)


def evaluate(episode, state, obj_pos, obj_quat, include_oracle_goals=False):
  """Generic Policy A rules plus the order check: one goal left and it is not the neighbour's
  (goal 1) means the neighbour went in first -> failure. Both in one step is accepted."""
  state, success, failure = _generic(episode, state, obj_pos, obj_quat, include_oracle_goals)
  order_fail = (jnp.sum(state.remaining) == 1) & ~state.remaining[1]
  return state, success & ~order_fail, failure | order_fail


oracle = base.oracle_generic


def prompt(episode) -> str:
  """Host-side prompt string: the direction word is written into the template."""
  w = np.asarray(episode.prompt.words)
  return prompts.fill(TEMPLATE, {"direction": DIRECTIONS[int(w[0])]})
