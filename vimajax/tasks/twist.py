"""Task 09 `twist` (spec 7.9): rotate every object of the named texture by the angle the example
scenes demonstrate (clockwise: target yaw = spawn yaw - θ).

Slots 0..n-1 the targets (n uniform in {1, 2}, each its own type, all the target texture), n..2 the
distractors (texture different from the target texture); all rigid, at random poses. One goal per
target: spawn reference point, yaw spawn - θ, the type's symmetry; Policy A, `pos_eps` 0.05,
rotation within 15°. θ uniform in {30°, ..., 150°} (the effective list, 7.9 quirk).

Example scenes i = 1..3: a type drawn among the spawned target types, a new size, a texture other
than the target texture, at one xy uniform in [0.4375, 0.5625] x [-0.375, 0.375] with yaw φ
(`before_twist_i`) and φ - θ (`after_twist_i`). `params` = (n, angle index); `fparams` = (θ,);
`prompt.words[0]` = target texture.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from vimajax.assets import encyclopedia as enc
from vimajax.layout import MAX_OBJECTS, SUCTION
from vimajax.tasks import base, placement as pl, prompts

NAME = "twist"
EE = SUCTION
N_SUPPORTS = 3
NUM_TOTAL = 3  # easy
TEMPLATE = ('"Twist" is defined as rotating object a specific angle. For examples: ' + " ".join(
    f"From {{before_twist_{i}}} to {{after_twist_{i}}}." for i in range(1, N_SUPPORTS + 1))
    + " Now twist all {twist_obj_texture} objects.")
EXAMPLE_LOW, EXAMPLE_HIGH = (0.4375, -0.375), (0.5625, 0.375)


@dataclasses.dataclass(frozen=True)
class Config:
  possible_dragged_obj: tuple[str, ...] = enc.ASYM9
  possible_dragged_obj_texture: tuple[str, ...] = enc.T49
  possible_angles_of_rotation: tuple[float, ...] = tuple(math.pi / 6 * k for k in range(1, 6))
  pos_eps: float = 0.05
  oracle_max_steps: int = NUM_TOTAL + 2


def default_config() -> Config:
  return Config()


def sample(key, cfg: Config) -> base.Episode:
  drag, dtex = base.ids(cfg.possible_dragged_obj), base.tex_ids(cfg.possible_dragged_obj_texture)
  if len(dtex) < 2:
    raise base.TaskError(f"{NAME} needs >= 2 textures, got {len(dtex)}")
  angles = np.asarray(cfg.possible_angles_of_rotation, np.float32)
  if np.any(angles <= base.ROT_EPS):
    raise base.TaskError(f"every twist angle must exceed 15°, got {cfg.possible_angles_of_rotation}")
  rs = base.Stream(key)
  n = rs.randint((), 1, 3)
  ai = rs.randint((), 0, len(angles))
  theta = jnp.asarray(angles)[ai]
  ttex = pl.choice(rs, dtex)
  other_tex = jnp.asarray(dtex) != ttex
  sc = pl.empty_scene(ee=EE)
  goals = base.Goals.empty()
  for i in range(NUM_TOTAL):
    kt = kx = ksz = kp = rs
    t = pl.choice(kt, drag)
    xtex, _ = pl.choice_masked(kx, dtex, other_tex)
    is_target = i < n
    sc = pl.place(kp, sc, i, t, base.sample_size(ksz, t), jnp.where(is_target, ttex, xtex), False)
    goals = goals.set(i, obj=i, pos=sc.ref_xy()[i], yaw=sc.yaw[i] - theta,
                      symmetry=jnp.asarray(base.SYMMETRY)[t], valid=is_target)
  distractor = (jnp.arange(MAX_OBJECTS) >= n) & (jnp.arange(MAX_OBJECTS) < NUM_TOTAL)

  entries = []
  for i in range(N_SUPPORTS):
    kx = ksz = rs
    t = sc.obj_type[rs.randint((), 0, n)]
    tex, _ = pl.choice_masked(kx, dtex, other_tex)
    sz = base.sample_size(ksz, t)
    ref = rs.uniform((2,), jnp.asarray(EXAMPLE_LOW), jnp.asarray(EXAMPLE_HIGH))
    phi = rs.uniform((), 0.0, 2 * jnp.pi)
    for name, yaw in ((f"before_twist_{i + 1}", phi), (f"after_twist_{i + 1}", phi - theta)):
      centre = ref - base.rot2(yaw, jnp.asarray(base.ORIGIN)[t][:2])
      fr = pl.put(pl.empty_scene(ee=EE), 0, t, sz, tex, False, centre, yaw)
      entries.append((name, prompts.SCENE, fr.layout()))
  spec = prompts.build_spec([ttex], entries)
  return base.make_episode(NAME, key, sc, goals, distractor, cfg.pos_eps, spec, params=(n, ai),
                           fparams=(theta,))


init_state = base.init_state
evaluate = functools.partial(base.evaluate_generic, policy="A", first_only_workspace=False,
                             distractor_when_done=False)
oracle = base.oracle_generic


def prompt(episode) -> str:
  """Host-side prompt string: the target texture's name is substituted."""
  w = np.asarray(episode.prompt.words)
  return prompts.fill(TEMPLATE, {"twist_obj_texture": prompts.texture_name(w[0])})
