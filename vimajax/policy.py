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
import numpy as np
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


# ------------------------------------------------------------------------------------------------
# What a learned policy sees: observation images (every step, inside the rollout) and the prompt
# (once, on the host before the rollout). Objects follow the training data (vimajax.data.objects):
# per view, slots in segmentation-id order (slot i -> id 3 + i), visible objects first.

IMAGE_FIELDS = ("crops", "bbox", "obj_mask", "rgb")
VIEWS = ("front", "top")  # models.obj_encoder.VIEWS order


def images_like(obs_slots: int, objects: bool, frames: bool, hw=(128, 256)):
  """models.Images of zeros for one env's observation: crops [2, N, 3, 32, 32], bbox [2, N, 4],
  obj_mask [2, N] (objects) and rgb [2, 3, H, W] (frames); unused fields None."""
  from models.vima import Images
  n, (h, w) = obs_slots, hw
  return Images(crops=jnp.zeros((2, n, 3, 32, 32), jnp.uint8) if objects else None,
                bbox=jnp.zeros((2, n, 4), jnp.int32) if objects else None,
                obj_mask=jnp.zeros((2, n), bool) if objects else None,
                rgb=jnp.zeros((2, 3, h, w), jnp.uint8) if frames else None)


def _views_to_images(out: dict, n_slots: int, objects: bool, frames: bool, ids) -> dict:
  """Host: render dict {"rgb": {cam: HWC}, "segm": {cam: HW}} -> numpy Images fields [V, ...],
  objects cut by the training data's rule (vimajax.data.objects.object_view)."""
  from vimajax.data.objects import object_view
  res = {}
  if objects:
    parts = [object_view(out["rgb"][v], out["segm"][v], np.asarray(ids), n_slots) for v in VIEWS]
    res["crops"] = np.stack([np.moveaxis(p["crop"], -1, -3) for p in parts])
    res["bbox"] = np.stack([p["bbox"] for p in parts]).astype(np.int32)
    res["obj_mask"] = np.stack([p["mask"] for p in parts])
  if frames:
    res["rgb"] = np.stack([np.moveaxis(out["rgb"][v], -1, 0) for v in VIEWS])
  return res


class CpuObserver:
  """Observation images from `vimajax.render.CpuRenderer` through `jax.pure_callback` (one host
  render per env and step: a host round trip, so CPU tests only; the GPU path is WarpObserver).

  world: vimajax.world.World; obs_slots: object slots per view (>= MAX_OBJECTS); objects /
  frames: which Images fields to fill (VIMA-style models / image baselines). The renderer's GL
  context lives on one private thread: every render (callbacks run on XLA's threads, prompts on
  the caller's) is handed to it. Call close() when done.
  """

  def __init__(self, world, obs_slots: int = 8, objects: bool = True, frames: bool = False,
               height: int = 128, width: int = 256):
    import concurrent.futures
    from vimajax.layout import MAX_OBJECTS, SEG_FIRST_OBJECT
    from vimajax.render import CpuRenderer
    if obs_slots < MAX_OBJECTS:
      raise ValueError(f"obs_slots={obs_slots} < MAX_OBJECTS={MAX_OBJECTS}")
    self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="cpu-observer")
    self.renderer = self._pool.submit(CpuRenderer, world, height, width).result()
    self.world, self.obs_slots = world, obs_slots
    self.objects, self.frames, self.hw = objects, frames, (height, width)
    self.ids = [SEG_FIRST_OBJECT + i for i in range(MAX_OBJECTS)]

  def like(self):
    """models.Images of zeros with one env's observation shapes."""
    return images_like(self.obs_slots, self.objects, self.frames, self.hw)

  def close(self):
    self._pool.submit(self.renderer.close).result()
    self._pool.shutdown()

  def host_images(self, layout, qpos, mode: str = "obs", n_slots: int | None = None) -> dict:
    """Host: numpy Images fields [V, ...] of one layout (qpos None: the layout's poses)."""
    out = self._pool.submit(self.renderer.render_one, layout, qpos, mode).result()
    return _views_to_images(out, n_slots or self.obs_slots, self.objects, self.frames, self.ids)

  def batch_images(self, reqs) -> list[dict]:
    """Host: [(layout, mode, n_slots)] -> numpy Images fields [V, ...] per request (layout poses)."""
    return [self.host_images(lay, None, mode, n) for lay, mode, n in reqs]

  def qpos(self, episode, pos, quat):
    """Traced: the world qpos with active slots at the given poses (others parked)."""
    w, lay = self.world, episode.layout
    hold = w.slot_hold_pose(lay)
    slots = jnp.where(lay.active[:, None], jnp.concatenate([pos, quat], -1), hold)
    return w.reset_qpos(lay).at[jnp.asarray(w.ix.slot_qpos)].set(slots)

  def __call__(self, episode, pos, quat, es=None):
    from models.vima import Images
    like = self.like()
    fields = [k for k in IMAGE_FIELDS if getattr(like, k) is not None]
    shapes = tuple(jax.ShapeDtypeStruct(getattr(like, k).shape, getattr(like, k).dtype)
                   for k in fields)

    def host(layout, qpos):
      f = self.host_images(jax.tree.map(np.asarray, layout), np.asarray(qpos))
      return tuple(np.asarray(f[k], s.dtype) for k, s in zip(fields, shapes))

    out = jax.pure_callback(host, shapes, episode.layout, self.qpos(episode, pos, quat),
                            vmap_method="sequential")
    return Images(**dict(zip(fields, out)))


class ItemsObserver:
  """Prompt images in ONE batched render (`vimajax.sim_render.WarpItems` on the GPU, or CpuItems):
  `batch_images` as CpuObserver's, object views from the device when the renderer cuts them."""

  def __init__(self, items, objects: bool = True, frames: bool = False):
    from vimajax.layout import MAX_OBJECTS, SEG_FIRST_OBJECT
    self.items, self.objects, self.frames = items, objects, frames
    self.ids = np.asarray([SEG_FIRST_OBJECT + i for i in range(MAX_OBJECTS)], np.int32)

  def batch_images(self, reqs) -> list[dict]:
    if not reqs:
      return []
    need = self.frames or not self.items.device_views
    out = self.items.render([(lay, None, mode, self.ids) for lay, mode, _ in reqs],
                            [need] * len(reqs))
    res = []
    for i, (_, _, n) in enumerate(reqs):
      rgb = out["rgb"][out["rgb_row"][i]] if need else None  # [V, H, W, 3]
      if self.items.device_views:
        f = {}
        if self.objects:
          pad = lambda x, fill=0: np.concatenate(
              [x, np.full((x.shape[0], n - x.shape[1]) + x.shape[2:], fill, x.dtype)], 1)
          f["crops"] = np.moveaxis(pad(out["crop"][i]), -1, -3)
          f["bbox"] = pad(out["bbox"][i]).astype(np.int32)
          f["obj_mask"] = pad(out["mask"][i], False)
        if self.frames:
          f["rgb"] = np.moveaxis(rgb, -1, 1)
      else:
        views = {"rgb": {v: rgb[k] for k, v in enumerate(VIEWS)},
                 "segm": {v: out["seg"][i][k] for k, v in enumerate(VIEWS)}}
        f = _views_to_images(views, n, self.objects, self.frames, self.ids)
      res.append(f)
    return res


class WarpObserver:
  """GPU: the MJX-Warp ray tracer inside the rollout (needs PhysicsExecutor: `es` is the
  WorldState). Per env, as `vimajax.render.WarpRenderer.render` does under its vmap."""

  def __init__(self, renderer, obs_slots: int = 8, objects: bool = True, frames: bool = False):
    self.r, self.obs_slots, self.objects, self.frames = renderer, obs_slots, objects, frames

  def like(self):
    return images_like(self.obs_slots, self.objects, self.frames, (128, 256))

  def __call__(self, episode, pos, quat, es=None):
    from mujoco import mjx
    from vimajax.data.objects import object_view_jax
    from models.vima import Images
    from vimajax import render as rd
    from vimajax.layout import MAX_OBJECTS, SEG_FIRST_OBJECT
    w, rc = self.r.world, self.r.rc.pytree()
    mx = w.mx.replace(**rd.mode_fields(w, w.env_fields(es.layout, es.held_rel), "obs"))
    d = mjx.refit_bvh(mx, es.data, rc)
    rgb, _, seg, _ = mjx.render_with_segmentation(mx, d, rc)
    ids = jnp.arange(MAX_OBJECTS) + SEG_FIRST_OBJECT
    crops, boxes, masks, frames = [], [], [], []
    for cam in rd.CAMERAS:
      k = self.r._cam_index[cam]
      img = jnp.round(mjx.get_rgb(rc, k, rgb) * 255.0).astype(jnp.uint8)
      sid = mjx.get_segmentation(rc, k, seg)
      sg = self.r._lut[jnp.where(sid < 0, -1, sid)]
      chw = jnp.moveaxis(img, -1, 0)
      v = object_view_jax(img, sg, ids, self.obs_slots)
      crops.append(jnp.moveaxis(v["crop"], -1, -3)), boxes.append(v["bbox"].astype(jnp.int32))
      masks.append(v["mask"]), frames.append(chw)
    st = lambda x: jnp.stack(x)
    return Images(crops=st(crops) if self.objects else None, bbox=st(boxes) if self.objects else None,
                  obj_mask=st(masks) if self.objects else None,
                  rgb=st(frames) if self.frames else None)


def build_prompts(episodes, taskset, tokenizer, observer, *, max_items: int,
                  prompt_slots: int, transform=None, keys=None):
  """Host: a batch of episodes -> PromptObs [B] (numpy); `observer` (CpuObserver or ItemsObserver)
  renders every prompt image of the batch in one `batch_images` call.

  The prompt string comes from the task (`taskset.prompt`), optionally passed through
  `transform(text, key) -> text` (robustness variants), tokenised with `tokenizer`
  (models.language.PromptTokenizer) into the model's item layout; each placeholder p of the
  episode's PromptSpec is rendered in its mode (object / scene) and cut into `prompt_slots`
  objects per view. Placeholders keep their PromptSpec index p (P = MAX_PLACEHOLDERS images).
  """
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
  got = observer.batch_images(reqs)  # one batched render of every prompt image
  per_ep = [[None] * host.prompt.names.shape[1] for _ in range(b)]
  for (i, p), f in zip(where, got):
    per_ep[i][p] = f
  imgs = []
  for per in per_ep:
    full = next(x for x in per if x is not None)
    per = [x if x is not None else {k: np.zeros_like(v) for k, v in full.items()} for x in per]
    imgs.append({k: np.stack([x[k] for x in per]) for k in full})
  st = lambda k: np.stack([im[k] for im in imgs]) if k in imgs[0] else None
  return PromptObs(item_type=np.stack([r[0] for r in rows]), word=np.stack([r[1] for r in rows]),
                   image=np.stack([r[2] for r in rows]),
                   images=Images(crops=st("crops"), bbox=st("bbox"), obj_mask=st("obj_mask"),
                                 rgb=st("rgb")))
