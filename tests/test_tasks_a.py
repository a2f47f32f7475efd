"""Tasks 01-07 over a batch of seeds on the CPU, without physics: kinematic-oracle success and step
counts (spec §10), determinism, layout validity, partition pools, prompt templates word for word,
and each task's success / failure rules on states built from sampled episodes."""
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimajax import tasks
from vimajax.assets import encyclopedia as enc
from vimajax.tasks import base, kinematic, partitions, placement as pl, prompts

TASKS_A = ("visual_manipulation", "scene_understanding", "rotate", "rearrange",
           "rearrange_then_restore", "novel_adj", "novel_noun")
B = 64
# Spec §10 oracle steps (data-generation mode): (min, max, mean).
STEPS = {"visual_manipulation": (1, 1, 1.0), "scene_understanding": (1, 1, 1.0),
         "rotate": (1, 1, 1.0), "rearrange": (1, 3, 2.0), "rearrange_then_restore": (2, 6, 4.0),
         "novel_adj": (1, 1, 1.0), "novel_noun": (1, 1, 1.0)}


# Test programs are small and run once: a lighter LLVM pipeline halves their compile time.
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def _jit(f, *args):
  return jax.jit(f).lower(*args).compile(FAST_COMPILE)


def _sel(tree, i):
  return jax.tree.map(lambda x: x[i], tree)


@pytest.fixture(scope="module", params=TASKS_A)
def run(request):
  name = request.param
  task = tasks.get_task(name)
  cfg = tasks.task_config(name, "train")
  keys = jax.vmap(lambda i: partitions.episode_key(name, "train", i))(jnp.arange(B))

  f = _jit(jax.vmap(lambda k: kinematic.sample_and_rollout(task, cfg, k)), keys)
  ep, r = f(keys)
  pos, quat = jax.vmap(base.initial_object_pose)(ep.layout)
  st = jax.vmap(task.init_state)(ep)
  ev = _jit(jax.vmap(lambda e, s, p, q: task.evaluate(e, s, p, q, False)), ep, st, pos, quat)
  return dict(name=name, task=task, cfg=cfg, keys=keys, ep=ep, r=r, f=f, ev=ev)


def test_kinematic_oracle_success_and_steps(run):
  ok = np.asarray(run["ep"].ok)
  # Sampling may fail as in VIMA (the harness moves to the next seed): e.g. task 02 with a frame
  # container and a frame distractor leaves no room (6 of 64 train seeds).
  assert ok.mean() >= 0.85, f"sampling failed in {1 - ok.mean():.0%} of episodes"
  succ = np.asarray(run["r"]["success"])[ok]
  assert succ.mean() >= 0.95, succ.mean()
  assert not np.asarray(run["r"]["failure"])[ok].any()
  steps = np.asarray(run["r"]["steps"])[ok & np.asarray(run["r"]["success"])]
  lo, hi, mean = STEPS[run["name"]]
  assert steps.min() >= lo and steps.max() <= hi, np.bincount(steps)
  assert abs(steps.mean() - mean) <= 0.25 * mean, steps.mean()
  assert steps.max() <= run["cfg"].oracle_max_steps


def test_determinism_independent_of_batch_position(run):
  ep2, r2 = run["f"](run["keys"][::-1])
  for a, b in zip(jax.tree.leaves((run["ep"], run["r"])), jax.tree.leaves((ep2, r2))):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[::-1])
  # Different seeds give different scenes.
  pos = np.asarray(run["ep"].layout.pos)
  assert len({p.round(4).tobytes() for p in pos}) > B // 2


def test_layouts_valid(run):
  ep = run["ep"]
  lay = ep.layout
  ok = np.asarray(ep.ok)
  act = np.asarray(lay.active)
  ref = np.asarray(base.ref_xy(lay.obj_type, lay.pos, lay.yaw))
  inside = (ref[..., 0] >= 0.25) & (ref[..., 0] <= 0.75) & (ref[..., 1] >= -0.5) & (ref[..., 1] <= 0.5)
  assert inside[act & ok[:, None]].all()
  np.testing.assert_allclose(np.asarray(lay.pos[..., 2])[act], np.asarray(lay.size[..., 2])[act] / 2,
                             atol=1e-6)
  # No two collision footprints overlap by more than 2 mm; the check flags a forced overlap.
  host = prompts.to_host(lay)
  assert not _overlapping(host)[ok].any()
  moved = jax.tree.map(np.copy, host)
  moved.pos[:, 1, :2] = _world_boxes(host)[0][:, 0]  # onto slot 0's first collision box
  both = host.active[:, 0] & host.active[:, 1]
  assert both.any() and _overlapping(moved)[both].all()
  # Goals point at real objects.
  g = ep.goals
  assert np.all(np.take_along_axis(act, np.asarray(g.obj), 1)[np.asarray(g.valid)])


def _world_boxes(lay):
  """Footprint boxes of every slot in world xy: centres [B, N, 2], half sizes [B, N, 2], yaws
  [B, N], used [B, N] with N = 8 slots x 5 boxes."""
  b = base.HULL_BOXES[lay.obj_type]  # [B, 8, 5, 10] collision boxes
  ext = base.EXTENT[lay.obj_type]
  scale = np.where(ext > 0, lay.size / np.where(ext > 0, ext, 1), 1)[:, :, None, :2]
  c, h = b[..., :2] * scale, b[..., 7:9] * scale
  by = np.asarray(base.yaw_of_quat(jnp.asarray(b[..., 3:7])))
  yaw = lay.yaw[:, :, None]
  wc = lay.pos[:, :, None, :2] + np.stack([np.cos(yaw) * c[..., 0] - np.sin(yaw) * c[..., 1],
                                           np.sin(yaw) * c[..., 0] + np.cos(yaw) * c[..., 1]], -1)
  use = lay.active[:, :, None] & np.all(h > 0, -1)
  nb = b.shape[0]
  return (wc.reshape(nb, -1, 2), h.reshape(nb, -1, 2), (yaw + by).reshape(nb, -1),
          use.reshape(nb, -1))


def _overlapping(lay):
  """bool [B]: two active slots whose footprint boxes overlap by more than 2 mm (separating axes)."""
  c, h, yaw, use = _world_boxes(lay)
  n = c.shape[1]
  d = c[:, :, None] - c[:, None, :]  # [B, N, N, 2]
  axes = np.stack([np.stack([np.cos(yaw), np.sin(yaw)], -1),
                   np.stack([-np.sin(yaw), np.cos(yaw)], -1)], 2)  # [B, N, 2 axes, 2]
  sep = np.zeros(d.shape[:3], bool)
  for who in (0, 1):  # candidate separating axes: those of box i, then those of box j
    ax = np.broadcast_to(axes[:, :, None] if who == 0 else axes[:, None, :], d.shape[:3] + (2, 2))
    dist = np.abs(np.einsum("bijd,bijad->bija", d, ax))
    rad_i = np.einsum("bijak,bik->bija", np.abs(np.einsum("bijad,bikd->bijak", ax, axes)), h)
    rad_j = np.einsum("bijak,bjk->bija", np.abs(np.einsum("bijad,bjkd->bijak", ax, axes)), h)
    sep |= np.any(dist > rad_i + rad_j - 0.002, -1)
  slot = np.arange(n) // 5
  pair = use[:, :, None] & use[:, None, :] & (slot[:, None] != slot[None, :])
  return np.any(pair & ~sep, (1, 2))


def _allowed(cfg):
  types = set(getattr(cfg, "possible_dragged_obj", ())) | set(getattr(cfg, "possible_base_obj", ()))
  tex = set(getattr(cfg, "possible_dragged_obj_texture", ())) | set(
      getattr(cfg, "possible_base_obj_texture", ())) | set(getattr(cfg, "distractor_obj_texture", ()))
  return {enc.object_index(n) for n in types}, {enc.texture_index(n) for n in tex}


def _check_pools(ep, cfg):
  types, texs = _allowed(cfg)
  lay = ep.layout
  act = np.asarray(lay.active) & np.asarray(ep.ok)[:, None]
  used_t = set(np.asarray(lay.obj_type)[act].tolist())
  used_x = set(np.asarray(lay.texture)[act].tolist())
  assert used_t <= types, [enc.OBJECT_NAMES[i] for i in used_t - types]
  assert used_x <= texs, [enc.TEXTURE_NAMES[i] for i in used_x - texs]
  dragged = set(getattr(cfg, "possible_dragged_obj", ()))
  movable = np.asarray(base.MOVABLE)[np.asarray(lay.obj_type)] & act
  assert {enc.OBJECT_NAMES[i] for i in np.asarray(lay.obj_type)[movable]} <= dragged
  pl_ = ep.prompt.layout
  pact = np.asarray(pl_.active) & (np.asarray(ep.prompt.kind) > 0)[..., None] & np.asarray(
      ep.ok)[:, None, None]
  assert set(np.asarray(pl_.obj_type)[pact].tolist()) <= types
  assert set(np.asarray(pl_.texture)[pact].tolist()) <= texs | {enc.GRAY}
  return used_t


def test_train_pools(run):
  used = _check_pools(run["ep"], run["cfg"])
  assert not {enc.OBJECT_NAMES[i] for i in used} & set(enc.NOVEL_DRAGGED + enc.NOVEL_BASE)


# 07 and 05 reuse the samplers of 01 and 04; one L3 compile per distinct sampler keeps this short.
L3_SAMPLERS = ("visual_manipulation", "scene_understanding", "rotate", "rearrange", "novel_adj")


def test_l3_pools_are_novel(run):
  name = run["name"]
  if name not in L3_SAMPLERS:
    pytest.skip(f"{name} shares its sampler with a task checked here")
  cfg = tasks.task_config(name, "L3")
  keys = jax.vmap(lambda i: partitions.episode_key(name, "L3", i))(jnp.arange(16))
  ep = _jit(jax.vmap(lambda k: run["task"].sample(k, cfg)), keys)(keys)
  assert np.asarray(ep.ok).mean() >= 0.8
  used = _check_pools(ep, cfg)
  movable = {enc.OBJECT_NAMES[i] for i in used if base.MOVABLE[i]}
  assert movable <= set(enc.NOVEL_DRAGGED)


SEEN_TEX = "|".join(re.escape(t) for t in enc.TEXTURE_NAMES)
ADJ = "(daxer|blicker|modier|kobar)"
DEMOS = " ".join(f"{{demo_blicker_obj_{i}}} is {{A}} than {{demo_less_blicker_obj_{i}}}."
                 for i in (1, 2, 3))
PATTERNS = {
    "visual_manipulation": [re.escape("Put the {dragged_obj_1} into the {base_obj}.")],
    "scene_understanding": [rf"Put the ({SEEN_TEX}) object in \{{scene\}} into the ({SEEN_TEX}) object\."],
    "rotate": [r"Rotate the \{dragged_obj\} (30|60|90|120|150) degrees\."],
    "rearrange": [re.escape("Rearrange to this {scene}.")],
    "rearrange_then_restore": [re.escape("Rearrange objects to this setup {scene} and then restore.")],
    "novel_adj": [re.escape(DEMOS).replace(re.escape("{A}"), ADJ)
                  + re.escape(" Put the ") + r"(less )?" + ADJ
                  + re.escape(" {dragged_obj} into the {base_obj}.")],
    "novel_noun": [r"This is a (\w+) \{dragged_obj_1\}\. This is a (\w+) \{base_obj\}\. Put a \1 into a \2\.",
                   r"This is a (\w+) \{base_obj\}\. This is a (\w+) \{dragged_obj_1\}\. Put a \2 into a \1\."],
}


def test_prompt_templates_word_for_word(run):
  seen = set()
  for i in range(16):
    e = prompts.to_host(_sel(run["ep"], i))
    s = run["task"].prompt(e)
    m = [re.fullmatch(p, s) for p in PATTERNS[run["name"]]]
    assert any(m), s
    seen.add(next(j for j, x in enumerate(m) if x))
    names = {n for kind, n in prompts.prompt_pieces(s) if kind == "image"}
    assert names == set(prompts.placeholders(e)), (s, prompts.placeholders(e).keys())
  if run["name"] == "novel_noun":
    assert seen == {0, 1}  # both definition orders occur
  if run["name"] == "novel_adj":
    e = prompts.to_host(run["ep"])
    assert set(e.prompt.words[:, 1].tolist()) == {0, 1}  # "less " and "" both occur
    assert set(e.prompt.words[:, 2].tolist()) == {0, 1, 2, 3}  # all four meanings


# ---------------------------------------------------------------------------------------------
# Success / failure rules on states built from the sampled episodes.

def _init(run):
  ep = run["ep"]
  pos, quat = jax.vmap(base.initial_object_pose)(ep.layout)
  return jax.vmap(run["task"].init_state)(ep), np.array(pos), np.array(quat)


def _goal_poses(ep, pos, quat, which):
  """Move the object of each goal g in `which` (per env: bool [B, G]) onto its target."""
  g = prompts.to_host(ep.goals)
  lay = prompts.to_host(ep.layout)
  pos, quat = pos.copy(), quat.copy()
  for b in range(B):
    for j in np.nonzero(which[b])[0]:
      s = g.obj[b, j]
      yaw = g.yaw[b, j]
      origin = base.ORIGIN[lay.obj_type[b, s]]
      c, si = math.cos(yaw), math.sin(yaw)
      pos[b, s, :2] = g.pos[b, j, :2] - np.array([c * origin[0] - si * origin[1],
                                                  si * origin[0] + c * origin[1]])
      quat[b, s] = np.asarray(base.quat_of_yaw(yaw))
  return pos, quat


def _steps(run, st, pos, quat, n):
  for _ in range(n):
    st, succ, fail = run["ev"](run["ep"], st, jnp.asarray(pos), jnp.asarray(quat))
  return st, np.asarray(succ), np.asarray(fail)


def test_solving_required_goals_succeeds_and_nothing_else_does(run):
  ep = run["ep"]
  ok = np.asarray(ep.ok)
  st, pos, quat = _init(run)
  st0, succ, fail = _steps(run, st, pos, quat, 1)  # reset pose: nothing done yet
  assert not succ[ok].any() and not fail[ok].any()
  g = prompts.to_host(ep.goals)
  required = g.valid & ~g.oracle_only
  if run["name"] == "rearrange_then_restore":  # the restore goals' targets are the reset poses
    required[:, 4:] = False
  p2, q2 = _goal_poses(ep, pos, quat, required)
  if run["name"] in ("rearrange", "rearrange_then_restore"):  # move a conflict distractor away
    conf = np.asarray(ep.params[:, 1]).astype(bool)
    p2[conf, 3, :2] = g.pos[conf, 0, :2]
  st, succ, fail = _steps(run, st0, p2, q2, base.MAX_GOALS)
  if run["name"] == "rearrange_then_restore":
    assert not succ[ok].any()  # the restore phase is still pending
    st, succ, fail = _steps(run, st, pos, quat, 2)  # back to the start poses
    conf = np.asarray(ep.params[:, 1]).astype(bool)
    ok = ok & ~conf  # the distractor still sits on its old target there
  assert succ[ok].all() and not fail[ok].any()


def test_goal_object_out_of_workspace_fails(run):
  st, pos, quat = _init(run)
  g = prompts.to_host(run["ep"].goals)
  first = np.argmax(g.valid & ~g.oracle_only, 1)
  obj = g.obj[np.arange(B), first]
  pos[np.arange(B), obj, 0] = 0.2  # off the table's near edge
  _, succ, fail = _steps(run, st, pos, quat, 1)
  ok = np.asarray(run["ep"].ok)
  assert fail[ok].all() and not succ[ok].any()


def test_task_specific_rules(run):
  name, ep = run["name"], run["ep"]
  ok = np.asarray(ep.ok)
  st, pos, quat = _init(run)
  g = prompts.to_host(ep.goals)
  lay = prompts.to_host(ep.layout)
  dis = np.asarray(ep.distractor)
  if name in ("visual_manipulation", "novel_noun", "novel_adj", "scene_understanding"):
    # The distractor put into the container fails; the target put onto the distractor fails.
    has = dis.any(1) & ok
    d = np.argmax(dis, 1)
    p2 = pos.copy()
    p2[np.arange(B), d, :2] = g.pos[:, 0, :2] + 0.02
    _, succ, fail = _steps(run, st, p2, quat, 1)
    assert fail[has].all() and not succ[has].any()
    p3 = pos.copy()
    p3[np.arange(B), g.obj[:, 0], :2] = lay.pos[np.arange(B), d, :2] + 0.03
    _, succ, fail = _steps(run, st, p3, quat, 1)
    assert fail[has].all()
  if name == "novel_adj":  # the confusion object is the distractor and shares the target's type
    assert (lay.obj_type[:, 1] == lay.obj_type[:, 2]).all()
    w = np.asarray(ep.prompt.words)
    height = w[:, 2] < 2
    assert (lay.size[height, 1, 2] != lay.size[height, 2, 2]).all()
    assert (lay.texture[~height, 1] != lay.texture[~height, 2]).all()
  if name == "novel_noun":  # the distractor has a third shape
    assert ((lay.obj_type[:, 2] != lay.obj_type[:, 0]) & (lay.obj_type[:, 2] != lay.obj_type[:, 1])).all()
  if name == "rotate":
    theta = np.asarray(ep.fparams[:, 0])
    for sign, want in ((-1, True), (1, False)):  # clockwise succeeds, counter-clockwise does not
      q2 = quat.copy()
      q2[:, 0] = np.asarray(base.quat_of_yaw(lay.yaw[:, 0] + sign * theta))
      _, succ, fail = _steps(run, st, pos, q2, 1)
      assert (succ[ok] == want).all() and not fail[ok].any()
    q2 = quat.copy()
    q2[:, 0] = np.asarray(base.quat_of_yaw(lay.yaw[:, 0] - theta + math.radians(16)))
    _, succ, _ = _steps(run, st, pos, q2, 1)
    assert not succ[ok].any()
  if name in ("rearrange", "rearrange_then_restore"):
    n, conf = np.asarray(ep.params[:, 0]), np.asarray(ep.params[:, 1]).astype(bool)
    assert set(n.tolist()) == {1, 2, 3} and conf.any() and (~conf & (n == 1)).any()
    assert not (conf & (n > 1)).any()
    # Conflict left on the target: the episode only fails once every object is in place.
    req = g.valid & ~g.oracle_only
    if name == "rearrange_then_restore":
      req[:, 4:] = False
    p2, q2 = _goal_poses(ep, pos, quat, req)
    _, succ, fail = _steps(run, st, p2, q2, 1)
    if name == "rearrange":
      assert fail[conf & ok].all() and succ[~conf & ok].all()
    else:
      assert not fail[ok].any() and not succ[ok].any()
    if name == "rearrange":  # with two objects, one in place is not enough
      two = (n >= 2) & ok
      one = g.valid & ~g.oracle_only & (np.arange(8) == 1)
      p3, q3 = _goal_poses(ep, pos, quat, one)
      _, succ, fail = _steps(run, st, p3, q3, 1)
      assert not succ[two].any() and not fail[two].any()
