"""Multimodal prompts (spec §6.6, §8): placeholder names, the spec of each placeholder's image, and
host-side string building.

In JAX a prompt is a `base.PromptSpec`: integer-coded text choices (`words`, meaning per task) and,
per image placeholder, its name id, its kind (OBJECT or SCENE) and a `Layout` the world renderer
draws (§8.3/8.4):
* OBJECT: slot 0 holds the object, with its VIMA origin at (0.5, 0, 0) and yaw π/2, its own size
  and texture, or the neutral "gray" texture, or ×7 scaling (sweep block); no table or plane.
* SCENE: the scene objects at their poses, on the table, as a workspace layout.
On the host, each task module's `prompt(episode)` fills its template (text placeholders substituted,
image placeholders kept as the literal `{name}`), and `prompt_pieces` splits the string.
"""
from __future__ import annotations

import math
import re

import jax
import jax.numpy as jnp
import numpy as np

from vimajax.assets import encyclopedia as enc
from vimajax.layout import Layout, MAX_OBJECTS
from vimajax.tasks import base

NONE, OBJECT, SCENE = 0, 1, 2
KIND_NAMES = ("none", "object", "scene")
OBJECT_IMAGE_XY = (0.5, 0.0)
OBJECT_IMAGE_YAW = math.pi / 2

# The 42 names the VIMA demo registers as whole-word tokens (§8.5; vima-policy §2.3).
PLACEHOLDER_NAMES: tuple[str, ...] = (
    ("base_obj", "base_obj_1", "base_obj_2", "dragged_obj")
    + tuple(f"dragged_obj_{i}" for i in range(1, 6))
    + ("swept_obj", "bounds", "constraint", "scene")
    + tuple(f"demo_blicker_obj_{i}" for i in range(1, 4))
    + tuple(f"demo_less_blicker_obj_{i}" for i in range(1, 4))
    + ("start_scene", "end_scene")
    + tuple(f"before_twist_{i}" for i in range(1, 4))
    + tuple(f"after_twist_{i}" for i in range(1, 4))
    + tuple(f"frame_{i}" for i in range(7))
    + ("ring", "hanoi_stand")
    + tuple(f"start_scene_{i}" for i in range(1, 4))
    + tuple(f"end_scene_{i}" for i in range(1, 4)))
assert len(PLACEHOLDER_NAMES) == 42


def placeholder_id(name: str) -> int:
  if name not in PLACEHOLDER_NAMES:
    raise base.TaskError(f"unknown placeholder {name!r}; valid: {', '.join(PLACEHOLDER_NAMES)}")
  return PLACEHOLDER_NAMES.index(name)


# ---------------------------------------------------------------------------------------------
# JAX side: placeholder layouts and the PromptSpec.

def object_image(obj_type, size, texture, *, gray=False, scale=1.0,
                 num_slots: int = MAX_OBJECTS) -> Layout:
  """A one-object Layout (§8.3): VIMA origin at (0.5, 0, 0), yaw π/2; `gray` (bool, may be traced)
  renders it in the neutral grey; `scale` multiplies its extents (7 for the sweep block)."""
  size = jnp.asarray(size, jnp.float32) * scale
  origin = jnp.asarray(base.ORIGIN)[obj_type] * scale
  xy = jnp.asarray(OBJECT_IMAGE_XY) - base.rot2(jnp.float32(OBJECT_IMAGE_YAW), origin[:2])
  pos = jnp.concatenate([xy, -origin[2:]])
  tex = jnp.where(jnp.asarray(gray), enc.GRAY, texture).astype(jnp.int32)
  lay = Layout.empty(num_slots)
  return lay.replace(obj_type=lay.obj_type.at[0].set(obj_type), size=lay.size.at[0].set(size),
                     texture=lay.texture.at[0].set(tex), pos=lay.pos.at[0].set(pos),
                     yaw=lay.yaw.at[0].set(OBJECT_IMAGE_YAW), active=lay.active.at[0].set(True))


def build_spec(words, entries) -> base.PromptSpec:
  """PromptSpec from `words` (list of int scalars, <= NUM_WORDS) and `entries`, a list of
  (name, kind, Layout) with at most MAX_PLACEHOLDERS items (names and kinds static)."""
  if len(words) > base.NUM_WORDS or len(entries) > base.MAX_PLACEHOLDERS:
    raise base.TaskError(f"prompt too large: {len(words)} words, {len(entries)} placeholders")
  w = jnp.full((base.NUM_WORDS,), -1, jnp.int32)
  for i, x in enumerate(words):
    w = w.at[i].set(jnp.asarray(x, jnp.int32))
  pad = base.MAX_PLACEHOLDERS - len(entries)
  names = [placeholder_id(n) for n, _, _ in entries] + [-1] * pad
  kinds = [k for _, k, _ in entries] + [NONE] * pad
  lays = [lay for _, _, lay in entries] + [Layout.empty(MAX_OBJECTS)] * pad
  layout = jax.tree.map(lambda *x: jnp.stack(x), *lays)
  return base.PromptSpec(words=w, names=jnp.asarray(names, jnp.int32),
                         kind=jnp.asarray(kinds, jnp.int32), layout=layout)


# ---------------------------------------------------------------------------------------------
# Host side.

_BRACES = re.compile(r"\{[^}]+\}")


def to_host(tree):
  """numpy copy of a (single-env) pytree."""
  return jax.tree.map(np.asarray, jax.device_get(tree))


def fill(template: str, text: dict[str, str]) -> str:
  """§6.6/§8.1: every `{key}` of `text` replaced by its value (value + space, last space dropped,
  which leaves the value itself, "less " included); image placeholders stay as `{name}`."""
  for k, v in text.items():
    template = template.replace("{" + k + "}", str(v))
  return template


def prompt_pieces(prompt: str, image_names=None) -> list[tuple[str, str]]:
  """Split a prompt into ("text", piece) and ("image", name) items in order (§8.5 a).

  A brace-delimited name is an image exactly when it is one of `image_names` (default: the 42
  placeholder names); empty text pieces are dropped.
  """
  names = set(PLACEHOLDER_NAMES if image_names is None else image_names)
  out, last = [], 0
  for m in _BRACES.finditer(prompt):
    name = m.group(0)[1:-1]
    if name not in names:
      continue
    if m.start() > last:
      out.append(("text", prompt[last:m.start()]))
    out.append(("image", name))
    last = m.end()
  if last < len(prompt):
    out.append(("text", prompt[last:]))
  return out


def placeholders(episode) -> dict[str, tuple[str, Layout]]:
  """name -> (kind name, numpy Layout) of the image placeholders of one (host) episode."""
  spec = to_host(episode.prompt)
  out = {}
  for i, n in enumerate(spec.names):
    if n >= 0:
      out[PLACEHOLDER_NAMES[n]] = (KIND_NAMES[spec.kind[i]],
                                   jax.tree.map(lambda x: x[i], spec.layout))
  return out


def texture_name(i) -> str:
  return enc.TEXTURE_NAMES[int(i)]
