"""Task 10 `follow_motion` (spec 7.10): move the object along the vertices shown in the frames.

Motion points: the 5 vertices of a regular pentagon of radius 0.19 around (0.5, 0). The sequence is
a random walk: a uniform start vertex, then `num_frames` - 1 = 2 steps to the previous or next
vertex (prob. 1/2 each; A -> B -> A is possible).

Slots: 0 the moving object (zero yaw, at the start vertex), 1 the centre object at (0.5, 0) with a
(type, texture) pair different from the moving object's. Goals: one per later vertex, in order;
Policy F, position only, 0.1. Strict sequence: a step that removes no goal fails. There is no
distractor check (the centre object is not a §6.3 distractor).

Each frame is a scene image of the moving object at vertex i plus a centre object that is sampled
independently of the workspace one (7.10 quirk). Objects rest on the table (VIMA spawns them at
their full height, hovering). `params` = (v0, v1, v2); `oracle_max_steps` is 2, the value after
reset (VIMA reports 4 before the first reset: `oracle_max_steps_at_construction`).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vimajax.assets import encyclopedia as enc
from vimajax.layout import MAX_OBJECTS, SUCTION
from vimajax.tasks import base, placement as pl, prompts

NAME = "follow_motion"
EE = SUCTION
NUM_FRAMES = 3  # easy
TEMPLATE = "Follow this motion for {dragged_obj}: " + " ".join(
    f"{{frame_{i}}}" for i in range(NUM_FRAMES)) + "."
CENTRE = (0.5, 0.0)


def motion_points(radius: float = 0.19, num: int = 5) -> np.ndarray:
  a = 2 * np.pi * np.arange(num) / num
  return np.stack([0.5 + radius * np.cos(a), radius * np.sin(a)], -1).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class Config:
  possible_dragged_obj: tuple[str, ...] = enc.D19
  possible_dragged_obj_texture: tuple[str, ...] = enc.T49
  circle_radius: float = 0.19
  num_possible_motion_points: int = 5
  pos_eps: float = 0.1
  oracle_max_steps: int = NUM_FRAMES - 1  # after reset
  oracle_max_steps_at_construction: int = NUM_FRAMES + 1


def default_config() -> Config:
  return Config()


def _pair(rs, drag, dtex, not_type, not_tex):
  """A uniform (type, texture) pair other than (not_type, not_tex), its sampled size."""
  k1 = k2 = rs
  allowed = ~((jnp.asarray(drag)[:, None] == not_type) & (jnp.asarray(dtex)[None, :] == not_tex))
  t, x, ok = pl.choice_pair(k1, drag, dtex, allowed)
  return t, x, base.sample_size(k2, t), ok


def strict_sequence(evaluate_fn):
  """Wrap an evaluate: a step that removes no goal (and does not succeed) fails (7.10, 7.11)."""

  def evaluate(episode, state, obj_pos, obj_quat, include_oracle_goals=False):
    before = state.n_removed
    state, success, failure = evaluate_fn(episode, state, obj_pos, obj_quat, include_oracle_goals)
    stalled = (state.n_removed == before) & ~success
    return state, success, failure | stalled

  return evaluate


def sample(key, cfg: Config) -> base.Episode:
  drag, dtex = base.ids(cfg.possible_dragged_obj), base.tex_ids(cfg.possible_dragged_obj_texture)
  npts = cfg.num_possible_motion_points
  pts = jnp.asarray(motion_points(cfg.circle_radius, npts))
  rs = base.Stream(key)
  v0 = rs.randint((), 0, npts)
  steps = jnp.where(rs.uniform((NUM_FRAMES - 1,)) < 0.5, 1, -1)
  verts = jnp.mod(v0 + jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(steps)]), npts)

  mt, mx = pl.choice(rs, drag), pl.choice(rs, dtex)
  msz = base.sample_size(rs, mt)
  ct, cx, csz, ok1 = _pair(rs, drag, dtex, mt, mx)
  sc = pl.empty_scene(ee=EE)
  sc = pl.put(sc, 0, mt, msz, mx, False, pts[verts[0]], 0.0)
  sc = pl.put(sc, 1, ct, csz, cx, False, jnp.asarray(CENTRE), 0.0)

  # Frames: the moving object at vertex i, plus an independently sampled centre object.
  ft, fx, fsz, ok2 = _pair(rs, drag, dtex, mt, mx)
  entries = [("dragged_obj", prompts.OBJECT, prompts.object_image(mt, sc.size[0], mx))]
  for i in range(NUM_FRAMES):
    fr = pl.put(pl.empty_scene(ee=EE), 0, mt, msz, mx, False, pts[verts[i]], 0.0)
    fr = pl.put(fr, 1, ft, fsz, fx, False, jnp.asarray(CENTRE), 0.0)
    entries.append((f"frame_{i}", prompts.SCENE, fr.layout()))
  spec = prompts.build_spec([], entries)

  goals = base.Goals.empty()
  for g in range(NUM_FRAMES - 1):
    goals = goals.set(g, obj=0, pos=pts[verts[g + 1]], yaw=0.0)
  return base.make_episode(NAME, key, sc, goals, jnp.zeros((MAX_OBJECTS,), bool), cfg.pos_eps,
                           spec, params=tuple(verts), ok=ok1 & ok2)


init_state = base.init_state
evaluate = strict_sequence(lambda *a: base.evaluate_generic(
    *a, policy="F", first_only_workspace=False, distractor_when_done=False))
oracle = base.oracle_generic


def prompt(episode) -> str:
  """Host-side prompt string (no text placeholders)."""
  return TEMPLATE
