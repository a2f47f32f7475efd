"""ONE policy interface for the oracle, every learned agent and every baseline (STYLE.md rule 4).

A `Policy` is a pair of pure functions on ONE env, so data generation, evaluation and DAgger share
one compiled rollout (`vimajax.rollout`):

  init_carry(episode: Episode, prompt: PromptObs | None) -> carry     once, after reset
  act(carry, obs: Obs, key) -> (carry, Action)                          every step

`Obs` holds everything an env can show; a policy reads what it is entitled to: the oracle reads the
privileged fields (object poses, task state; the episode is in its carry), a learned agent reads
only `images` (object crops/boxes or frames, `models.Images` without the batch axis) and `ee`.
`PromptObs` is the multimodal prompt in the model's format (items + prompt images), built on the
host before the rollout (`vimajax.rollout.prompt_obs`); the oracle takes None.

`needs_images` / `needs_prompt` tell the rollout and the harness what to render; the oracle needs
neither, so an oracle rollout never renders.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from vimajax.tasks.base import Action, Episode, TaskState


@struct.dataclass
class Obs:
  """What one env shows at one step. Shapes for one env (S object slots)."""

  obj_pos: jnp.ndarray  # float32 [S, 3] privileged: object frames (bbox centres)
  obj_quat: jnp.ndarray  # float32 [S, 4] privileged: (w, x, y, z)
  task_state: TaskState  # privileged: goals remaining etc.
  ee: jnp.ndarray  # int32 [] 0 suction, 1 spatula
  step: jnp.ndarray  # int32 [] actions taken so far
  images: Any = None  # models.Images of this step ([V, N, ...]) or None when not rendered


@struct.dataclass
class PromptObs:
  """The prompt in the model's format (models.vima.Prompt without the batch axis)."""

  item_type: jnp.ndarray  # int32 [L_items] 0 pad, 1 word, 2 image
  word: jnp.ndarray  # int32 [L_items] token ids
  image: jnp.ndarray  # int32 [L_items] prompt image index p
  images: Any  # models.Images [P, V, N_p, ...]


@dataclasses.dataclass(frozen=True)
class Policy:
  name: str
  init_carry: Callable[[Episode, PromptObs | None], Any]
  act: Callable[[Any, Obs, jax.Array], tuple[Any, Action]]
  needs_images: bool = False
  needs_prompt: bool = False


def oracle_policy(taskset) -> Policy:
  """The tasks' jittable oracles (privileged state), dispatched on `episode.task_id` through
  `taskset.oracle` (a `vimajax.rollout.TaskSet`)."""

  def init_carry(episode, prompt=None):
    return episode

  def act(episode, obs: Obs, key):
    return episode, taskset.oracle(key, episode, obs.task_state, obs.obj_pos, obs.obj_quat)

  return Policy("oracle", init_carry, act)


def bins_to_action(bins) -> Action:
  """Predicted bins int [12] -> Action (the released demo's decoding, models.action)."""
  from models import action as act
  a = act.bins_to_action(bins)
  return Action(a["pose0_position"], a["pose0_rotation"], a["pose1_position"],
                a["pose1_rotation"])


def model_policy(model, params, obs_like, max_steps: int, name: str = "") -> Policy:
  """A learned agent or baseline (`models.make_model`) behind the Policy interface.

  model: a module with `start(prompt, obs_like, max_steps)` and `step(state, obs, ee, prev)`
  (batched: this adds and removes a batch axis of 1; the rollout's vmap batches it). params: its
  params ({"params": ...} is added here). obs_like: models.Images of ONE env's observation (zeros
  are fine: only shapes and structure are read). Actions are the argmax of each head (§8, no
  sampling); the chosen bins are re-embedded as the next step's action token.
  """
  from models import vima as mv
  variables = {"params": params}
  add = lambda t: jax.tree.map(lambda x: x[None], t)

  def init_carry(episode, prompt: PromptObs):
    if prompt is None:
      raise ValueError(f"policy {name or type(model).__name__} needs a PromptObs")
    p = mv.Prompt(prompt.item_type[None], prompt.word[None], prompt.image[None],
                  add(prompt.images))
    state = model.apply(variables, p, add(obs_like), max_steps, method="start")
    return dict(model=state, prev=jnp.zeros((12,), jnp.int32))

  def act(carry, obs: Obs, key):
    del key  # deterministic argmax decoding
    logits, state = model.apply(variables, carry["model"], add(obs.images), obs.ee[None],
                                carry["prev"][None], method="step")
    bins = jnp.stack([jnp.argmax(l[0], -1) for l in logits]).astype(jnp.int32)
    return dict(model=state, prev=bins), bins_to_action(bins)

  return Policy(name or getattr(model, "cfg", None) and model.cfg.model or "model", init_carry,
                act, needs_images=True, needs_prompt=True)


def random_policy() -> Policy:
  """Uniform random actions inside the bounds (a floor for the tables; needs nothing rendered)."""
  from vimajax.tasks.base import WORKSPACE_HIGH, WORKSPACE_LOW, clip_action

  def act(carry, obs, key):
    k1, k2, k3 = jax.random.split(key, 3)
    lo, hi = jnp.asarray(WORKSPACE_LOW), jnp.asarray(WORKSPACE_HIGH)
    p = jax.random.uniform(k1, (2, 2), minval=lo, maxval=hi)
    yaw = jax.random.uniform(k2, (), minval=-jnp.pi, maxval=jnp.pi)
    ident = jnp.array([0.0, 0.0, 0.0, 1.0])
    q = jnp.array([0.0, 0.0, jnp.sin(yaw / 2), jnp.cos(yaw / 2)])
    del k3
    return carry, clip_action(Action(p[0], ident, p[1], q))

  return Policy("random", lambda episode, prompt=None: jnp.zeros(()), act)
