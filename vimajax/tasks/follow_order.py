"""Task 11 `follow_order` (spec 7.11): restack the objects in the order the frames show.

Three objects of one type and one size with three distinct textures stand at x = 0.5,
y in {-0.25, 0, 0.25} (positions 0-2, zero yaw). A move (i -> j) takes the top object of stack i to
the top of stack j. The move sequence is uniform among the 24 sequences of 2 moves whose source is
not empty when the move happens (`SEQUENCES`).

Slots: 0-2 the stacking objects (slot = initial position), 3 a distractor of another type at a
random pose. Goals: one per move, the moved object -> position j (xy only); Policy F, position only,
0.1; strict sequence as task 10 (a step that removes no goal fails). No §6.3 distractor check.
Frames are scene images of the stacking objects only, at their (possibly stacked) poses.
`params` = (sequence index,).
"""
from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from vimajax.assets import encyclopedia as enc
from vimajax.layout import MAX_OBJECTS, SUCTION
from vimajax.tasks import base, placement as pl, prompts
from vimajax.tasks.follow_motion import strict_sequence

NAME = "follow_order"
EE = SUCTION
NUM_FRAMES = 3  # easy
NUM_POS = 3
TEMPLATE = "Stack objects in this order " + " ".join(
    f"{{frame_{i}}}" for i in range(NUM_FRAMES)) + "."
POS_XY = np.array([[0.5, -0.5 + 0.25 * (i + 1)] for i in range(NUM_POS)], np.float32)


def _sequences(num_pos: int = NUM_POS, num_moves: int = NUM_FRAMES - 1):
  """All valid move sequences: moved object [N, M], destination [N, M], and per frame each object's
  (position, level) [N, M + 1, num_pos, 2]."""
  moves = [(i, j) for i in range(num_pos) for j in range(num_pos) if i != j]
  objs, dests, frames = [], [], []
  for seq in itertools.product(moves, repeat=num_moves):
    stacks = [[k] for k in range(num_pos)]
    fr = [[(k, 0) for k in range(num_pos)]]
    mo, de, ok = [], [], True
    for i, j in seq:
      if not stacks[i]:
        ok = False
        break
      o = stacks[i].pop()
      stacks[j].append(o)
      mo.append(o)
      de.append(j)
      where = {ob: (p, lv) for p, st in enumerate(stacks) for lv, ob in enumerate(st)}
      fr.append([where[k] for k in range(num_pos)])
    if ok:
      objs.append(mo)
      dests.append(de)
      frames.append(fr)
  return (np.asarray(objs, np.int32), np.asarray(dests, np.int32), np.asarray(frames, np.int32))


SEQ_OBJ, SEQ_DEST, SEQ_FRAMES = _sequences()
assert SEQ_OBJ.shape[0] == 24


@dataclasses.dataclass(frozen=True)
class Config:
  possible_dragged_obj: tuple[str, ...] = enc.D19
  possible_dragged_obj_texture: tuple[str, ...] = enc.T49
  pos_eps: float = 0.1
  oracle_max_steps: int = NUM_FRAMES + 1


def default_config() -> Config:
  return Config()


def sample(key, cfg: Config) -> base.Episode:
  drag, dtex = base.ids(cfg.possible_dragged_obj), base.tex_ids(cfg.possible_dragged_obj_texture)
  if len(dtex) < NUM_POS or len(drag) < 2:
    raise base.TaskError(f"{NAME} needs >= {NUM_POS} textures and >= 2 types")
  rs = base.Stream(key)
  t = pl.choice(rs, drag)
  sz = base.sample_size(rs, t)
  texs = pl.choice_distinct(rs, dtex, NUM_POS)
  h = base.geometry_size(t, sz)[2]
  ok = sz[0] < 0.25  # VIMA rejects a setup whose spacing is not larger than the object
  sc = pl.empty_scene(ee=EE)
  for k in range(NUM_POS):
    sc = pl.put(sc, k, t, sz, texs[k], False, jnp.asarray(POS_XY[k]), 0.0)
  xt, _ = pl.choice_masked(rs, drag, jnp.asarray(drag) != t)
  xsz = base.sample_size(rs, xt)
  sc = pl.place(rs, sc, NUM_POS, xt, xsz, pl.choice(rs, dtex), False)
  seq = rs.randint((), 0, SEQ_OBJ.shape[0])

  entries = []
  frames = jnp.asarray(SEQ_FRAMES)[seq]  # [F, 3, 2]
  for f in range(NUM_FRAMES):
    fr = pl.empty_scene(ee=EE)
    for k in range(NUM_POS):
      p, lv = frames[f, k, 0], frames[f, k, 1]
      fr = pl.put(fr, k, t, sz, texs[k], False, jnp.asarray(POS_XY)[p], 0.0, z=lv * h + h / 2)
    entries.append((f"frame_{f}", prompts.SCENE, fr.layout()))
  spec = prompts.build_spec([], entries)

  goals = base.Goals.empty()
  for m in range(NUM_FRAMES - 1):
    goals = goals.set(m, obj=jnp.asarray(SEQ_OBJ)[seq, m],
                      pos=jnp.asarray(POS_XY)[jnp.asarray(SEQ_DEST)[seq, m]], yaw=0.0)
  return base.make_episode(NAME, key, sc, goals, jnp.zeros((MAX_OBJECTS,), bool), cfg.pos_eps,
                           spec, params=(seq,), ok=ok)


init_state = base.init_state
evaluate = strict_sequence(lambda *a: base.evaluate_generic(
    *a, policy="F", first_only_workspace=False, distractor_when_done=False))
oracle = base.oracle_generic


def prompt(episode) -> str:
  """Host-side prompt string (no text placeholders)."""
  return TEMPLATE
