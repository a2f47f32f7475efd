"""ONE policy interface for the oracle, every learned agent and every baseline (STYLE.md rule 4).

A `Policy` is a pair of pure functions on ONE env, so data generation, evaluation and DAgger share
one compiled rollout (`vimajax.rollout`):

  init_carry(episode: Episode, prompt: PromptObs | None) -> carry     once, after reset
  act(carry, obs: Obs, key) -> (carry, Action)                          every step

`Obs` holds everything an env can show; a policy reads what it is entitled to: the oracle reads the
privileged fields (object poses, task state; the episode is in its carry), a learned agent reads
only `images` (object crops/boxes or frames, `models.Images` without the batch axis) and `ee`.
`PromptObs` is the multimodal prompt in the model's format (items + prompt images), built on the
host before the rollout (`build_prompts` below); the oracle takes None.

`needs_images` / `needs_prompt` tell the rollout and the harness what to render; the oracle needs
neither, so an oracle rollout never renders.

The observers (what a learned policy sees: `CpuObserver`, `ItemsObserver`, `WarpObserver`,
`images_like`) live in `vimajax.observers`; this module re-exports them.
"""
from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable

import jax
import numpy as np
import jax.numpy as jnp
from flax import struct

from vimajax.observers import (IMAGE_FIELDS, VIEWS, CpuObserver, ItemsObserver,  # noqa: F401
                               WarpObserver, _views_to_images, images_like)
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

  if not name:
    name = model.cfg.model if hasattr(model, "cfg") else type(model).__name__
  return Policy(name, init_carry, act, needs_images=True, needs_prompt=True)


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


def build_prompts(episodes, taskset, tokenizer, observer, *, max_items: int,
                  prompt_slots: int, transform=None, keys=None, clock=None):
  """Host: a batch of episodes -> PromptObs [B] (numpy); `observer` (CpuObserver or ItemsObserver)
  renders every prompt image of the batch in one `batch_images` call.

  The prompt string comes from the task (`taskset.prompt`), optionally passed through
  `transform(text, key) -> text` (robustness variants), tokenised with `tokenizer`
  (models.language.PromptTokenizer) into the model's item layout; each placeholder p of the
  episode's PromptSpec is rendered in its mode (object / scene) and cut into `prompt_slots`
  objects per view. Placeholders keep their PromptSpec index p (P = MAX_PLACEHOLDERS images).
  clock: a collections.Counter that gains the seconds of text_s (fetch, prompt strings,
  tokenising), images_s (the batched render and crops) and stack_s (assembly); None: not timed.
  """
  t0 = time.perf_counter()
  from models.vima import Images, make_prompt_layout
  from vimajax.tasks import prompts as pr
  host = jax.tree.map(np.asarray, jax.device_get(episodes))
  b = host.task_id.shape[0]
  rows, reqs, where = [], [], []
  for i in range(b):
    ep = jax.tree.map(lambda x: x[i], host)
    text = taskset.prompt(ep)
    if transform is not None:
      text = transform(text, None if keys is None else keys[i])
    names = {pr.PLACEHOLDER_NAMES[n]: p for p, n in enumerate(ep.prompt.names) if n >= 0}
    items = tokenizer.tokenize_prompt(text, list(names))
    rows.append(make_prompt_layout(items, max_items, names))
    for p in range(ep.prompt.names.shape[0]):
      kind = int(ep.prompt.kind[p])
      if ep.prompt.names[p] >= 0 and kind != pr.NONE:
        lay = jax.tree.map(lambda x: x[p], ep.prompt.layout)
        reqs.append((lay, pr.KIND_NAMES[kind], prompt_slots))
        where.append((i, p))
  t1 = time.perf_counter()
  got = observer.batch_images(reqs)  # one batched render of every prompt image
  t2 = time.perf_counter()
  per_ep = [[None] * host.prompt.names.shape[1] for _ in range(b)]
  for (i, p), f in zip(where, got):
    per_ep[i][p] = f
  imgs = []
  for per in per_ep:
    full = next(x for x in per if x is not None)
    per = [x if x is not None else {k: np.zeros_like(v) for k, v in full.items()} for x in per]
    imgs.append({k: np.stack([x[k] for x in per]) for k in full})
  st = lambda k: np.stack([im[k] for im in imgs]) if k in imgs[0] else None
  out = PromptObs(item_type=np.stack([r[0] for r in rows]), word=np.stack([r[1] for r in rows]),
                  image=np.stack([r[2] for r in rows]),
                  images=Images(crops=st("crops"), bbox=st("bbox"), obj_mask=st("obj_mask"),
                                rgb=st("rgb")))
  if clock is not None:
    clock["text_s"] += t1 - t0
    clock["images_s"] += t2 - t1
    clock["stack_s"] += time.perf_counter() - t2
  return out
