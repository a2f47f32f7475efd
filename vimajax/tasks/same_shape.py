"""Task 15 `same_shape` (spec 7.15): put every object sharing the container's profile into it.

As task 14 (`same_texture`, same slots, goals, rules and per-episode bowl tolerance), except that
the 2 targets are dragged objects whose profile equals the container's (textures from the dragged
pool, repeats allowed) and the distractor has a different profile (texture from the dragged pool
minus the target textures). With the default pools a square-like container gets shorter blocks and
a circle-like one rings (train) or rounds (L3).
"""
from __future__ import annotations

import dataclasses

from vimajax.assets import encyclopedia as enc
from vimajax.tasks import base, same_texture

NAME = "same_shape"
EE = same_texture.EE
TEMPLATE = "Put all objects with the same profile as {base_obj} into it."


@dataclasses.dataclass(frozen=True)
class Config(same_texture.Config):
  pass


def default_config() -> Config:
  return Config()


def sample(key, cfg: Config) -> base.Episode:
  return same_texture.sample_with(key, cfg, NAME, "profile")


init_state = same_texture.init_state
evaluate = same_texture.evaluate
oracle = same_texture.oracle


def prompt(episode) -> str:
  """Host-side prompt string (no text placeholders)."""
  return TEMPLATE
