"""Tasks 08-17 on the CPU without physics: kinematic-oracle success and step counts (spec §10),
determinism, partition pools, prompt templates word for word, and every success / failure rule
with its tolerances on hand-built states.

`kinematic.rollout` runs the oracles: suction tasks with ideal pick-and-place, the sweeps with
`kinematic.apply_push`: a kinematic push model in which blocks in the spatula's swept corridor are
carried in front of the blade (no physics), with `constraint_check` at 16 blade positions a push.
One compiled program per task (sampling + rollout over B seeds), one for its evaluate.
"""
import math
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimajax import tasks
from vimajax.assets import encyclopedia as enc
from vimajax.tasks import base, kinematic, partitions, prompts, sweeps

TASKS_B = ("novel_adj_and_noun", "twist", "follow_motion", "follow_order",
           "sweep_without_exceeding", "sweep_without_touching", "same_texture", "same_shape",
           "manipulate_old_neighbor", "pick_in_order_then_restore")
SWEEPS = ("sweep_without_exceeding", "sweep_without_touching")
B = 50
# Spec §10 measured oracle steps: (min, max, mean).
STEPS = {"novel_adj_and_noun": (1, 3, 1.04), "twist": (1, 2, 1.6), "follow_motion": (2, 2, 2.0),
         "follow_order": (2, 2, 2.0), "sweep_without_exceeding": (1, 8, 1.5),
         "sweep_without_touching": (2, 9, 3.7), "same_texture": (2, 2, 2.0),
         "same_shape": (2, 3, 2.03), "manipulate_old_neighbor": (2, 2, 2.0),
         "pick_in_order_then_restore": (3, 4, 3.0)}
# Deviations that take more steps than the peer's max: task 13's turn-clear pushes (the oracle's
# `traverse_preference`: a lane push out and back first) take up to 12 (13 of 1000 kinematic L4
# episodes, seed 7, take 11 or 12; mean 4.22).
STEPS_MAX = {"sweep_without_touching": 12}
FAST_COMPILE = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def _jit(f, *args):
  return jax.jit(f).lower(*args).compile(FAST_COMPILE)


def _sel(tree, i):
  return jax.tree.map(lambda x: x[i], tree)


def _level(name):
  return "train" if name in partitions.PARTITIONS["train"] else "L4"


@pytest.fixture(scope="module", params=TASKS_B)
def run(request):
  name = request.param
  task = tasks.get_task(name)
  level = _level(name)
  cfg = tasks.task_config(name, level)
  keys = jax.vmap(lambda i: partitions.episode_key(name, level, i))(jnp.arange(B))

  f = _jit(jax.vmap(lambda k: kinematic.sample_and_rollout(task, cfg, k)), keys)
  ep, r = f(keys)
  e0 = _sel(ep, 0)
  pos, quat = base.initial_object_pose(e0.layout)
  st = task.init_state(e0)
  ev = _jit(lambda e, s, p, q: task.evaluate(e, s, p, q, False), e0, st, pos, quat)
  oracle = jax.jit(lambda e, s, p, q: task.oracle(None, e, s, p, q))  # compiled at its first use
  return dict(name=name, task=task, cfg=cfg, level=level, keys=keys, ep=ep, r=r, f=f, ev=ev,
              oracle=oracle)


class Env:
  """One episode plus a mutable pose, stepped through the task's compiled evaluate."""

  def __init__(self, run, i=0):
    self.ep = _sel(run["ep"], i)
    self.ev = run["ev"]
    self.pos, self.quat = (np.array(x) for x in base.initial_object_pose(self.ep.layout))
    self.state = run["task"].init_state(self.ep)
    self.step()  # reset's action-less evaluation (result discarded)

  def put(self, slot, xy, yaw=None):
    self.pos[slot, :2] = xy
    if yaw is not None:
      self.quat[slot] = np.asarray(base.quat_of_yaw(yaw))
    return self

  def step(self):
    self.state, s, f = self.ev(self.ep, self.state, jnp.asarray(self.pos), jnp.asarray(self.quat))
    return bool(s), bool(f)


def _find(run, pred):
  for i in range(B):
    if pred(_sel(run["ep"], i)) and bool(run["ep"].ok[i]):
      return i
  pytest.skip("no episode with the wanted property in this batch")


# ---------------------------------------------------------------------------------------------
# Property tests over the batch.

def test_kinematic_oracle_success_and_steps(run):
  ok = np.asarray(run["ep"].ok)
  assert ok.mean() >= 0.85, f"sampling failed in {1 - ok.mean():.0%} of episodes"
  succ = np.asarray(run["r"]["success"])[ok]
  assert succ.mean() >= 0.95, succ.mean()
  steps = np.asarray(run["r"]["steps"])[ok & np.asarray(run["r"]["success"])]
  lo, hi, mean = STEPS[run["name"]]
  hi = STEPS_MAX.get(run["name"], hi)
  assert steps.min() >= lo and steps.max() <= min(hi, run["cfg"].oracle_max_steps), np.bincount(
      steps)
  assert abs(steps.mean() - mean) <= 0.25 * mean, steps.mean()


def test_determinism_independent_of_batch_position(run):
  ep2, r2 = run["f"](run["keys"][::-1])
  for a, b in zip(jax.tree.leaves((run["ep"], run["r"])), jax.tree.leaves((ep2, r2))):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[::-1])
  pos = np.asarray(run["ep"].layout.pos)
  assert len({p.round(4).tobytes() for p in pos}) > B // 2  # different seeds, different scenes


def _pool(cfg, field, default=None):
  names = getattr(cfg, field, default)
  return set((enc.texture_ids if field.endswith("texture") else enc.object_ids)(names))


def test_sampling_respects_pools(run):
  """Every slot's type and texture come from the level's pools for its role (spec 5, 7)."""
  name, cfg, ep = run["name"], run["cfg"], prompts.to_host(run["ep"])
  lay = ep.layout
  drag = _pool(cfg, "possible_dragged_obj", ())
  dtex = _pool(cfg, "possible_dragged_obj_texture")
  bas = _pool(cfg, "possible_base_obj", ())
  btex = _pool(cfg, "possible_base_obj_texture", ())
  for i in range(B):
    act = lay.active[i]
    t, x, fixed = lay.obj_type[i], lay.texture[i], lay.fixed[i]
    if name in SWEEPS:
      assert set(t[act]) <= set(enc.object_ids(enc.SWEEP_OBJECTS))
      blocks = act & ~fixed
      assert set(x[blocks]) <= dtex and set(x[act & fixed]) <= btex
      assert x[0] != x[1]  # line texture differs from the rectangle's
      continue
    movable = act & ~fixed
    if name in ("twist", "follow_motion", "follow_order"):
      assert set(t[act]) <= drag and set(x[act]) <= dtex and not fixed[act].any()
      continue
    if name == "novel_adj_and_noun":
      assert set(t[1:3]) <= drag and set(t[3:5]) <= drag | bas and t[0] in bas
      assert set(x[3:5]) <= dtex | btex and x[0] in btex
      continue
    assert set(t[movable]) <= drag and set(t[act & fixed]) <= bas
    assert set(x[act & fixed]) <= btex
    if name == "same_texture":  # targets wear the container's (base-pool) texture
      assert (x[1:3] == x[0]).all() and x[3] in dtex and x[3] != x[0]
    else:
      assert set(x[movable]) <= dtex
    if name == "same_shape":  # targets share the container's profile, the distractor does not
      prof = base.PROFILE[t]
      assert (prof[1:3] == prof[0]).all() and prof[3] != prof[0] and x[3] not in x[1:3]


def test_train_level_has_no_novel_objects(run):
  if run["level"] != "train" or run["name"] in SWEEPS:
    pytest.skip("task not in train or uses fixed sweep objects")
  lay = prompts.to_host(run["ep"].layout)
  novel = set(enc.object_ids(enc.NOVEL_DRAGGED + enc.NOVEL_BASE))
  assert not novel & set(lay.obj_type[lay.active].tolist())
  novel_tex = set(enc.texture_ids(enc.NOVEL_TEXTURES))
  assert not novel_tex & set(lay.texture[lay.active].tolist())


@pytest.mark.parametrize("name", ["same_shape", "pick_in_order_then_restore", "twist"])
def test_l3_pools(name):
  """L3 (novel objects): same_shape targets are shorter blocks (square-like containers) or rounds
  (circle-like), pick_in_order_then_restore uses pallets only, twist the letter R only."""
  task, cfg = tasks.get_task(name), tasks.task_config(name, "L3")
  keys = jax.vmap(lambda i: partitions.episode_key(name, "L3", i))(jnp.arange(32))
  lay = prompts.to_host(_jit(jax.vmap(lambda k: task.sample(k, cfg).layout), keys)(keys))
  t = lay.obj_type
  novel = set(enc.object_ids(enc.NOVEL_DRAGGED + enc.NOVEL_BASE))
  if name == "same_shape":
    sq = np.isin(t[:, 0], enc.object_ids(("pallet",)))
    assert sq.any() and (~sq).any()
    assert (t[sq, 1:3] == enc.object_index("shorter block")).all()
    assert (t[~sq, 1:3] == enc.object_index("round")).all()
    assert set(t[:, 3].tolist()) <= set(enc.object_ids(enc.SAME_SHAPE_NOVEL_DRAGGED))
    assert (base.PROFILE[t[:, 3]] != base.PROFILE[t[:, 0]]).all()
  elif name == "pick_in_order_then_restore":
    assert (t[:, :6] == enc.object_index("pallet")).all()
    assert set(t[:, 6].tolist()) <= novel
  else:
    assert (t[:, :3] == enc.object_index("letter R")).all()


def _expected_prompt(name, e, cfg):
  w = e.prompt.words
  demos = " ".join(f"{{demo_blicker_obj_{i}}} is {{novel_adj}} than {{demo_less_blicker_obj_{i}}}."
                   for i in (1, 2, 3))
  if name == "novel_adj_and_noun":
    nd, nb = cfg.novel_names[w[4]], cfg.novel_names[w[5]]
    defs = [f"This is a {nd} {{dragged_obj}}.", f"This is a {nb} {{base_obj}}."]
    s = " ".join((defs[::-1] if w[6] else defs) + [demos, f"Put the {{adv}}{{novel_adj}} {nd} into "
                                                           f"the {nb}."])
    return s.replace("{novel_adj}", cfg.novel_adjectives[w[0]]).replace(
        "{adv}", "less " if w[1] else "")
  if name == "twist":
    return ('"Twist" is defined as rotating object a specific angle. For examples: From '
            "{before_twist_1} to {after_twist_1}. From {before_twist_2} to {after_twist_2}. From "
            "{before_twist_3} to {after_twist_3}. Now twist all "
            f"{enc.TEXTURE_NAMES[w[0]]} objects.")
  if name == "follow_motion":
    return "Follow this motion for {dragged_obj}: {frame_0} {frame_1} {frame_2}."
  if name == "follow_order":
    return "Stack objects in this order {frame_0} {frame_1} {frame_2}."
  if name in SWEEPS:
    verb = "exceeding" if name == "sweep_without_exceeding" else "touching"
    det = ("any", "one", "two", "three", "all")[w[0]]
    return f"Sweep {det} {{swept_obj}} into {{bounds}} without {verb} {{constraint}}."
  if name == "same_texture":
    return "Put all objects with the same texture as {base_obj} into it."
  if name == "same_shape":
    return "Put all objects with the same profile as {base_obj} into it."
  if name == "manipulate_old_neighbor":
    d = ("north", "south", "west", "east")[w[0]]
    return ("First put {dragged_obj} into {base_obj} then put the object that was previously at "
            f"its {d} into the same {{base_obj}}.")
  return ("Put {dragged_obj} into {base_obj_1} then {base_obj_2}. Finally restore it into its "
          "original container.")


def test_prompt_templates_word_for_word(run):
  name = run["name"]
  for i in range(6):
    e = prompts.to_host(_sel(run["ep"], i))
    s = run["task"].prompt(e)
    assert s == _expected_prompt(name, e, run["cfg"])
    names = {n for kind, n in prompts.prompt_pieces(s) if kind == "image"}
    assert names == set(prompts.placeholders(e))
    assert not re.search(r"\{(?!(%s)\})" % "|".join(names), s), s  # no other braces
  if name == "novel_adj_and_noun":
    e = prompts.to_host(run["ep"])
    assert (e.prompt.words[:, 4] != e.prompt.words[:, 5]).all()  # two distinct nouns
    assert set(e.prompt.words[:, 6].tolist()) == {0, 1}  # both definition orders occur
  if name in SWEEPS:
    e = prompts.to_host(run["ep"])
    n, det, req = e.params[:, 0], e.params[:, 1], e.params[:, 2]
    assert (sweeps.DET_COUNT[det] <= n).all()
    assert (req == np.where(det == 4, n, sweeps.DET_COUNT[det])).all()


# ---------------------------------------------------------------------------------------------
# Hand-built states, per task.

def _only(run, *names):
  if run["name"] not in names:
    pytest.skip(f"rule of {names}")


def test_container_tasks_rules(run):
  """08, 14, 15: tolerance both sides, distractor rules 1 and 2, success, workspace."""
  _only(run, "novel_adj_and_noun", "same_texture", "same_shape")
  name = run["name"]
  bowl = enc.object_index("bowl")
  cases = [_find(run, lambda e: e.layout.obj_type[0] != bowl)]
  if name != "novel_adj_and_noun":
    cases.append(_find(run, lambda e: e.layout.obj_type[0] == bowl))
  for i in cases:
    env = Env(run, i)
    eps = float(env.ep.pos_eps)
    want = 0.0875 if int(env.ep.layout.obj_type[0]) == bowl and name != "novel_adj_and_noun" else (
        0.1 if name == "novel_adj_and_noun" else 0.125)
    assert math.isclose(eps, want, rel_tol=1e-6)
    target = np.asarray(env.ep.goals.pos[0, :2])
    obj = int(env.ep.goals.obj[0])
    assert env.put(obj, target + [eps + 0.003, 0]).step() == (False, False)
    s, f = env.put(obj, target + [0, eps - 0.003]).step()
    if name == "novel_adj_and_noun":
      assert (s, f) == (True, False)  # one goal
    else:
      assert (s, f) == (False, False)
      assert env.put(2, target - [eps - 0.003, 0]).step() == (True, False)
  dis = [int(k) for k in np.flatnonzero(np.asarray(env.ep.distractor))]
  for d in dis:  # rule 1: a distractor at the container
    env = Env(run, cases[0])
    assert env.put(d, np.asarray(env.ep.goals.pos[0, :2])).step() == (False, True)
  env = Env(run, cases[0])  # rule 2: a goal object put onto a distractor
  obj = int(env.ep.goals.obj[0])
  assert env.put(obj, env.pos[dis[-1], :2] + [0.02, 0]).step() == (False, True)
  env = Env(run, cases[0])
  assert env.put(obj, [0.76, 0.0]).step() == (False, True)  # out of the workspace


def test_twist_rules(run):
  _only(run, "twist")
  i = _find(run, lambda e: int(e.params[0]) == 1)
  env = Env(run, i)
  g = env.ep.goals
  theta = float(env.ep.fparams[0])
  xy0, yaw0 = np.asarray(g.pos[0, :2]), float(env.ep.layout.yaw[0])
  assert math.isclose(float(g.yaw[0]), yaw0 - theta, abs_tol=1e-5)  # clockwise
  assert env.put(0, xy0, yaw0 + theta).step() == (False, False)  # the wrong direction
  assert env.put(0, xy0 + [0.051, 0], yaw0 - theta).step() == (False, False)  # pos_eps 0.05
  assert env.put(0, xy0, yaw0 - theta + math.radians(16)).step() == (False, False)  # rot_eps 15°
  assert env.put(0, xy0 + [0.049, 0], yaw0 - theta + math.radians(14)).step() == (True, False)
  env = Env(run, i)
  assert env.put(1, xy0 + [0.03, 0]).step() == (False, True)  # distractor on the target spot


def test_strict_sequence_rules(run):
  """10, 11: every step must complete exactly the next goal; 0.1 both sides."""
  _only(run, "follow_motion", "follow_order")
  env = Env(run)
  g = env.ep.goals
  assert env.step() == (False, True)  # a step without progress fails
  env = Env(run)
  o0, o1 = int(g.obj[0]), int(g.obj[1])
  t0, t1 = np.asarray(g.pos[0, :2]), np.asarray(g.pos[1, :2])
  if not np.allclose(t0, t1) and o0 == o1:
    assert env.put(o1, t1).step() == (False, True)  # jumping to the later goal fails
  env = Env(run)
  assert env.put(o0, t0 + [0.101, 0]).step() == (False, True)
  env = Env(run)
  assert env.put(o0, t0 + [0.099, 0]).step() == (False, False)
  assert env.put(o1, t1).step() == (True, False)


def test_manipulate_old_neighbor_rules(run):
  _only(run, "manipulate_old_neighbor")
  env = Env(run)
  g = env.ep.goals
  tgt, nb, c = int(g.obj[0]), int(g.obj[1]), np.asarray(g.pos[0, :2])
  lay = env.ep.layout
  # The neighbour is the target's grid neighbour in the named direction.
  d = int(env.ep.prompt.words[0])
  step = np.array([[-0.125, 0], [0.125, 0], [0, -0.25], [0, 0.25]])[d]
  np.testing.assert_allclose(np.asarray(lay.pos[nb, :2]) - np.asarray(lay.pos[tgt, :2]), step,
                             atol=1e-5)
  assert env.put(nb, c).step() == (False, True)  # neighbour first
  env = Env(run)
  assert env.put(tgt, c + [0.099, 0]).step() == (False, False)
  assert env.put(nb, c - [0.099, 0]).step() == (True, False)
  env = Env(run)
  assert env.put(tgt, c).put(nb, c + [0, 0.05]).step() == (True, False)  # both in one step
  env = Env(run)
  other = [k for k in range(1, 6) if k not in (tgt, nb)][0]
  assert env.put(other, c + [0.05, 0]).step() == (False, True)  # a distractor in the container
  env = Env(run)
  assert env.put(tgt, c + [0.101, 0]).step() == (False, False)


def test_pick_in_order_then_restore_rules(run):
  _only(run, "pick_in_order_then_restore")
  env = Env(run)
  g = env.ep.goals
  o = int(g.obj[0])
  t1, t2, orig = (np.asarray(g.pos[k, :2]) for k in range(3))
  assert env.put(o, t2).step() == (False, True)  # target 2 before target 1
  env = Env(run)
  assert env.put(o, t1 + [0.051, 0]).step() == (False, False)  # pos_eps 0.05
  assert env.put(o, t1 + [0.049, 0]).step() == (False, False)
  assert env.put(o, orig).step() == (False, False)  # back home early: allowed, no credit
  assert env.put(o, t2 - [0.049, 0]).step() == (False, False)
  assert env.put(o, orig).step() == (True, False)


def test_sweep_rules(run):
  _only(run, *SWEEPS)
  i = _find(run, lambda e: int(e.params[0]) >= 2 and int(e.params[2]) == 1)
  env = Env(run, i)
  zone, line = sweeps.zone_box(env.ep), sweeps.line_box(env.ep)
  x_lo, x_hi = float(zone.x_lo), float(zone.x_hi)
  ident = np.asarray(base.quat_of_yaw(0.0))
  s0, s1, d0 = 2, 3, 5
  env.quat[:] = ident
  # The 8 sample points sit at -0.015 / +0.005 from the centre: asymmetric tolerances.
  assert env.put(s0, [x_lo + 0.0149, 0.0]).step() == (False, False)
  assert int(env.state.n_removed) == 0
  y = 0.12  # beside the short line of task 13
  assert env.put(s0, [x_hi - 0.0049, y]).step() == (False, False)
  y_hi = float(zone.y_hi)
  assert env.put(s0, [x_hi - 0.0051, y_hi - 0.0049]).step() == (False, False)
  assert env.put(s0, [x_hi - 0.0051, -y_hi + 0.0149]).step() == (False, False)
  assert env.put(s0, [x_hi - 0.0051, y_hi - 0.0051]).step() == (True, False)  # exact count 1
  env = Env(run, i)
  env.quat[:] = ident
  assert env.put(s0, [x_lo + 0.0151, 0.0]).step() == (True, False)
  env = Env(run, i)
  env.quat[:] = ident
  mid = (x_lo + x_hi) / 2
  assert env.put(s0, [mid, 0.0]).put(s1, [mid, 0.05]).step() == (False, True)  # over the count
  env = Env(run, i)
  env.quat[:] = ident
  assert env.put(d0, [x_hi + 0.0149, 0.0]).step() == (False, True)  # a distractor point inside
  env = Env(run, i)
  env.quat[:] = ident
  assert env.put(d0, [x_hi + 0.0151, 0.0]).step() == (False, False)
  # The line: a swept point inside latches the violation even after the block leaves it.
  env = Env(run, i)
  env.quat[:] = ident
  lx = float((line.x_lo + line.x_hi) / 2)
  st = run["task"].module.constraint_check(env.ep, env.state, jnp.asarray(env.put(
      s0, [float(line.x_hi) + 0.0149, 0.0]).pos), jnp.asarray(env.quat))
  assert bool(st.flags[sweeps.FLAG_CONSTRAINT])
  env.state = st
  assert env.put(s0, [mid, 0.0]).step() == (False, True)
  env = Env(run, i)
  env.quat[:] = ident
  st = run["task"].module.constraint_check(env.ep, env.state, jnp.asarray(env.put(
      s0, [float(line.x_hi) + 0.0151, 0.0]).pos), jnp.asarray(env.quat))
  assert not bool(st.flags[sweeps.FLAG_CONSTRAINT])
  st = run["task"].module.constraint_check(env.ep, env.state, jnp.asarray(env.put(
      s0, [lx, float(line.y_hi) + 0.0149]).pos), jnp.asarray(env.quat))
  assert bool(st.flags[sweeps.FLAG_CONSTRAINT])
  # Distractors never trigger the constraint.
  env = Env(run, i)
  env.quat[:] = ident
  st = run["task"].module.constraint_check(env.ep, env.state, jnp.asarray(env.put(
      d0, [lx, 0.0]).pos), jnp.asarray(env.quat))
  assert not bool(st.flags[sweeps.FLAG_CONSTRAINT])
  env = Env(run, i)
  assert env.put(s1, [0.751, 0.0]).step() == (False, True)  # pending block off the table


def test_sweep_all_needs_every_block(run):
  _only(run, *SWEEPS)
  i = _find(run, lambda e: int(e.params[1]) == 4 and int(e.params[0]) >= 2)
  env = Env(run, i)
  n = int(env.ep.params[0])
  zone = sweeps.zone_box(env.ep)
  mid = float((zone.x_lo + zone.x_hi) / 2)
  env.quat[:] = np.asarray(base.quat_of_yaw(0.0))
  for k in range(n - 1):
    assert env.put(2 + k, [mid, -0.1 + 0.05 * k]).step() == (False, False)
  assert env.put(2 + n - 1, [mid, 0.1]).step() == (True, False)


def test_touching_oracle_turns_clear_of_the_block_it_pushed(run):
  """Task 13: after the lane push along -x (the block stops CARRY_SHORT before (0.37, Y_LANE),
  or, turned, its reach from the blade), the next push turns the blade off that block: the router's
  straight push into the rectangle takes the 5 cm blade over it (the H200's flung blocks)."""
  _only(run, "sweep_without_touching")
  from vimajax.tasks import sweep_push
  t13 = run["task"].module
  env = Env(run, _find(run, lambda e: int(e.params[0]) == 1))
  lane_target = np.array([0.37, sweeps.Y_LANE], np.float32)
  west = np.array([-1.0, 0.0], np.float32)
  for yaw in (0.0, 0.5):
    q = np.asarray(base.quat_of_yaw(yaw))
    reach = float(sweep_push.footprint_reach(jnp.asarray(q)[None], jnp.asarray(west))[0])
    for stop in (sweep_push.CARRY_SHORT, sweep_push.PUSH_SHORT - sweeps.BLADE_HALF_THICK - reach):
      env.put(2, lane_target - stop * west, yaw)
      pos, quat = jnp.asarray(env.pos), jnp.asarray(env.quat)
      match, dirs = t13.last_push(pos[2, :2], quat[2])
      assert bool(match.any())
      np.testing.assert_allclose(np.asarray(dirs[jnp.argmax(match)]), west, atol=1e-3)
      a = run["oracle"](env.ep, env.state, pos, quat)
      gap = sweep_push.blade_traverse_gap(pos[2, :2], quat[2], jnp.asarray(west),
                                          a.pose0_position, a.pose1_position)
      assert float(gap) > t13.TRAVERSE_MARGIN, (yaw, stop, a)
      router = jnp.array([0.39, 0.0])  # a ~90 deg turn: over the block for some nearby last push
      assert not bool(t13.traverse_is_clear(env.ep, pos, quat, 2, router))
  env.put(2, [0.70, 0.05], 0.3)  # where no push ends: not pushed last
  assert not bool(t13.last_push(jnp.asarray(env.pos[2, :2]), jnp.asarray(env.quat[2]))[0].any())


def test_touching_oracle_turns_off_its_block_without_a_clear_push(run):
  """Task 13, the state before the H200's miss 164 (d3ef1d8, step 2): the block just pushed along
  the lane (true push -174 deg) also fits a push at -148 deg, for which no target's move is clear
  (`traverse_is_clear` rejects all 16), so the oracle took the router's push into the rectangle,
  whose blade move passed over the block (flung 29 cm on the GPU). The fallback now takes the
  target with the fewest crossings (`traverse_preference`): its move clears the block."""
  _only(run, "sweep_without_touching")
  from vimajax.tasks import sweep_push
  t13 = run["task"].module
  env = Env(run, _find(run, lambda e: int(e.params[0]) == 1))
  env.put(2, [0.3970, -0.1971], -2.3806)
  pos, quat = jnp.asarray(env.pos), jnp.asarray(env.quat)
  targets = sweeps.phase_candidates_13(pos[2, :2])[0]
  assert not any(bool(t13.traverse_is_clear(env.ep, pos, quat, 2, t)) for t in targets)
  true_dir = sweep_push.push_direction(jnp.array([0.6672, -0.1639]), jnp.array([0.37, -0.19375]))
  router = jnp.array([0.39, 0.0])
  old = sweep_push.blade_traverse_gap(pos[2, :2], quat[2], true_dir,
                                      t13.push_start(env.ep, pos, quat, 2, router), router)
  assert float(old) < 0.0
  a = run["oracle"](env.ep, env.state, pos, quat)
  gap = sweep_push.blade_traverse_gap(pos[2, :2], quat[2], true_dir, a.pose0_position,
                                      a.pose1_position)
  assert float(gap) > t13.TRAVERSE_MARGIN, a


def test_sweep_geometry_matches_spec(run):
  _only(run, *SWEEPS)
  ep = prompts.to_host(run["ep"])
  lay = ep.layout
  if run["name"] == "sweep_without_exceeding":
    x_c = ep.fparams[:, sweeps.F_LINE_X]
    assert (x_c >= 0.3425 - 1e-6).all() and (x_c <= 0.437 + 1e-6).all() and x_c.std() > 0.01
    np.testing.assert_allclose(ep.fparams[:, sweeps.F_ZONE_XLO], x_c + 0.035, atol=1e-6)
    np.testing.assert_allclose(ep.fparams[:, sweeps.F_TARGET_X],
                               ((x_c + 0.02) + 0.545) / 2 + 0.015, atol=1e-6)
    np.testing.assert_allclose(ep.fparams[:, sweeps.F_LINE_HALF_L], 0.16875, atol=1e-6)
  else:
    np.testing.assert_allclose(ep.fparams[:, sweeps.F_LINE_X], 0.496, atol=1e-6)
    np.testing.assert_allclose(ep.fparams[:, [sweeps.F_ZONE_XLO, sweeps.F_ZONE_XHI]],
                               np.broadcast_to([0.304, 0.476], (B, 2)), atol=1e-6)
  n = ep.params[:, 0]
  counts = np.bincount(n, minlength=4)[1:]
  assert counts[0] > counts[1] and counts[0] > counts[2]  # P(n=1) = 0.5
  blocks = lay.active[:, 2:] & ~lay.fixed[:, 2:]
  assert (blocks.sum(1) == 2 * n).all()  # as many distractors as swept blocks
  xy = lay.pos[:, 2:, :2][blocks]
  assert (xy[:, 0] >= 0.57).all() and (xy[:, 0] <= 0.75).all()  # the two birth corners
  assert (lay.ee == 1).all()


def test_pending_goal_object_out_of_workspace_fails(run):
  """§6.4 for every task: the first pending goal's object off the table fails (x > 0.75)."""
  env = Env(run)
  o = int(env.ep.goals.obj[0])
  assert env.step() == (False, run["name"] in ("follow_motion", "follow_order"))
  env = Env(run)
  assert env.put(o, [0.7501, 0.0]).step() == (False, True)


def test_neighbour_onto_distractor_fails(run):
  _only(run, "manipulate_old_neighbor")
  env = Env(run)
  tgt, nb = int(env.ep.goals.obj[0]), int(env.ep.goals.obj[1])
  other = [k for k in range(1, 6) if k not in (tgt, nb)][0]
  assert env.put(tgt, env.pos[other, :2] + [0.05, 0]).step() == (False, True)
