"""Shared task machinery on hand-built states: tolerances, goal policies, distractor and workspace
rules, the generic oracle, the free-space sampler, prompts, partitions and the registry (CPU)."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimajax.assets import encyclopedia as enc
from vimajax import tasks
from vimajax.tasks import base, kinematic, partitions, placement as pl, prompts

T = enc.object_index
BLOCK, CONTAINER, FRAME, LETTER_A, BOWL = (T("block"), T("container"), T("frame"), T("letter A"),
                                           T("bowl"))
EPS = 0.1


def _scene():
  """Container at (0.5, 0.25); blocks in slots 1, 2; a letter-A distractor in slot 3."""
  sc = pl.empty_scene()
  sc = pl.put(sc, 0, CONTAINER, (0.16, 0.16, 0.05), 0, True, (0.5, 0.25), 0.3)
  sc = pl.put(sc, 1, BLOCK, (0.07,) * 3, 1, False, (0.4, -0.3), 0.0)
  sc = pl.put(sc, 2, BLOCK, (0.07,) * 3, 2, False, (0.6, -0.3), 0.0)
  sc = pl.put(sc, 3, LETTER_A, (0.144, 0.144, 0.036), 3, False, (0.6, 0.0), 0.0)
  return sc


def _episode(goal_specs, distractor_slots=(3,), pos_eps=EPS):
  """goal_specs: list of (obj, xy, yaw, symmetry, oracle_only)."""
  sc = _scene()
  g = base.Goals.empty()
  for i, (obj, xy, yaw, sym, oo) in enumerate(goal_specs):
    g = g.set(i, obj=obj, pos=jnp.asarray(xy), yaw=yaw, symmetry=sym, oracle_only=oo)
  dis = jnp.zeros((8,), bool).at[jnp.asarray(distractor_slots, jnp.int32)].set(True)
  spec = prompts.build_spec([], [])
  return base.make_episode("visual_manipulation", jax.random.PRNGKey(0), sc, g, dis, pos_eps, spec)


def _poses(ep, **moves):
  """Object poses with slot k moved: moves = {"s1": (x, y, yaw), ...}."""
  pos, quat = base.initial_object_pose(ep.layout)
  for k, (x, y, yaw) in moves.items():
    s = int(k[1:])
    pos = pos.at[s, :2].set(jnp.array([x, y]))
    quat = quat.at[s].set(base.quat_of_yaw(yaw))
  return pos, quat


@pytest.fixture(scope="module")
def ev():
  """Jitted evaluate_generic for each (policy, first_only, when_done) option set."""
  cache = {}

  def get(policy="F", first_only=True, when_done=False):
    k = (policy, first_only, when_done)
    if k not in cache:
      cache[k] = jax.jit(lambda e, s, p, q, inc: base.evaluate_generic(
          e, s, p, q, inc, policy=policy, first_only_workspace=first_only,
          distractor_when_done=when_done))
    return cache[k]
  return get


TARGET = (0.5, 0.25)


def test_position_tolerance_strict_both_sides(ev):
  ep = _episode([(1, TARGET, 0.0, 0.0, False)])
  f = ev()
  for dx, want in ((0.0999, True), (0.1001, False), (-0.0999, True)):
    pos, quat = _poses(ep, s1=(TARGET[0] + dx, TARGET[1], 0.0))
    st, succ, fail = f(ep, base.init_state(ep), pos, quat, False)
    assert bool(succ) == want and not bool(fail), dx
    assert bool(st.remaining[0]) == (not want)


def test_rotation_tolerance_and_symmetry():
  d = math.radians
  assert bool(base.yaw_close(0.0, d(14.9), 2 * math.pi))
  assert not bool(base.yaw_close(0.0, d(15.1), 2 * math.pi))
  assert bool(base.yaw_close(0.0, d(-14.9) + 2 * math.pi, 2 * math.pi))  # wraps
  assert bool(base.yaw_close(0.0, d(90 + 14.9), math.pi / 2))  # folded by the symmetry
  assert not bool(base.yaw_close(0.0, d(90 + 15.1), math.pi / 2))
  assert not bool(base.yaw_close(0.0, d(22.5), math.pi / 4))  # π/4 symmetry: 22.5° off
  assert bool(base.yaw_close(0.0, d(123.0), 0.0))  # symmetry 0: rotation ignored


def test_pose_goal_checks_rotation(ev):
  yaw_t = 1.0
  ep = _episode([(1, TARGET, yaw_t, 2 * math.pi, False)])
  f = ev("A", False)
  for dyaw, want in ((math.radians(14.5), True), (math.radians(15.5), False),
                     (math.radians(-14.5), True)):
    pos, quat = _poses(ep, s1=(TARGET[0] + 0.05, TARGET[1], yaw_t + dyaw))
    _, succ, fail = f(ep, base.init_state(ep), pos, quat, False)
    assert bool(succ) == want and not bool(fail)


def test_policy_f_credits_in_order_and_policy_a_at_once(ev):
  goals = [(1, TARGET, 0.0, 0.0, False), (2, (0.5, -0.1), 0.0, 0.0, False)]
  ep = _episode(goals)
  f, a = ev("F"), ev("A")
  # Only the second goal met: F gives no credit, A removes it.
  pos, quat = _poses(ep, s2=(0.5, -0.1, 0.0))
  st, succ, _ = f(ep, base.init_state(ep), pos, quat, False)
  assert list(np.asarray(st.remaining[:2])) == [True, True] and not bool(succ)
  st_a, succ_a, _ = a(ep, base.init_state(ep), pos, quat, False)
  assert list(np.asarray(st_a.remaining[:2])) == [True, False] and not bool(succ_a)
  # Both met: F removes the first this step and the second on the next (an extra step).
  pos, quat = _poses(ep, s1=(*TARGET, 0.0), s2=(0.5, -0.1, 0.0))
  st, succ, _ = f(ep, st, pos, quat, False)
  assert list(np.asarray(st.remaining[:2])) == [False, True] and not bool(succ)
  st, succ, fail = f(ep, st, pos, quat, False)
  assert bool(succ) and not bool(fail) and int(st.n_removed) == 2 and int(st.num_steps) == 3
  _, succ_a, _ = a(ep, base.init_state(ep), pos, quat, False)
  assert bool(succ_a)


def test_achieved_goals_stay_removed(ev):
  ep = _episode([(1, TARGET, 0.0, 0.0, False), (2, (0.5, -0.1), 0.0, 0.0, False)])
  f = ev("A", False)
  pos, quat = _poses(ep, s1=(*TARGET, 0.0))
  st, _, _ = f(ep, base.init_state(ep), pos, quat, False)
  pos, quat = _poses(ep, s1=(0.4, -0.3, 0.0), s2=(0.5, -0.1, 0.0))  # object 1 moved away again
  st, succ, _ = f(ep, st, pos, quat, False)
  assert bool(succ)


def test_oracle_only_goals(ev):
  # Goal 0 oracle-only (move slot 2), goal 1 required.
  ep = _episode([(2, (0.5, -0.1), 0.0, 0.0, True), (1, TARGET, 0.0, 0.0, False)],
                distractor_slots=())
  f = ev("F")
  pos, quat = _poses(ep, s1=(*TARGET, 0.0))
  # Agent mode: the oracle-only goal is skipped and not required.
  st, succ, _ = f(ep, base.init_state(ep), pos, quat, False)
  assert bool(succ) and bool(st.remaining[0])
  # Data-generation mode: Policy F tests goals[0] first, so the required goal waits.
  st, succ, _ = f(ep, base.init_state(ep), pos, quat, True)
  assert not bool(succ) and bool(st.remaining[1])
  pos, quat = _poses(ep, s1=(*TARGET, 0.0), s2=(0.5, -0.1, 0.0))
  st, _, _ = f(ep, st, pos, quat, True)
  st, succ, _ = f(ep, st, pos, quat, True)
  assert bool(succ) and int(st.n_removed) == 2


def test_distractor_rules(ev):
  ep = _episode([(1, TARGET, 0.0, 0.0, False)])
  f = ev()
  # Rule 1: the distractor at the target, just inside / just outside pos_eps.
  for dx, want in ((0.099, True), (0.101, False)):
    pos, quat = _poses(ep, s3=(TARGET[0] + dx, TARGET[1], 0.0))
    _, succ, fail = f(ep, base.init_state(ep), pos, quat, False)
    assert bool(fail) == want and not bool(succ)
  # Rule 2: the goal object put next to the distractor (at 0.6, 0.0).
  pos, quat = _poses(ep, s1=(0.6, 0.09, 0.0))
  _, _, fail = f(ep, base.init_state(ep), pos, quat, False)
  assert bool(fail)
  # A violation beats success in the same step.
  pos, quat = _poses(ep, s1=(*TARGET, 0.0), s3=(TARGET[0], TARGET[1] - 0.05, 0.0))
  _, succ, fail = f(ep, base.init_state(ep), pos, quat, False)
  assert bool(fail) and not bool(succ)


def test_distractor_rule_2_uses_object_symmetry(ev):
  ep = _episode([(1, TARGET, 0.0, 2 * math.pi, False)])
  f = ev("A", False)
  near = (0.6, 0.05)
  for yaw, want in ((0.1, True), (math.radians(40), False)):
    pos, quat = _poses(ep, s1=(*near, yaw))
    _, _, fail = f(ep, base.init_state(ep), pos, quat, False)
    assert bool(fail) == want


def test_distractor_check_when_done_only(ev):
  ep = _episode([(1, TARGET, 0.0, 0.0, False), (2, (0.5, -0.1), 0.0, 0.0, False)])
  f = ev("A", False, True)
  pos, quat = _poses(ep, s1=(*TARGET, 0.0), s3=(0.5, -0.12, 0.0))  # distractor on goal 2's target
  st, succ, fail = f(ep, base.init_state(ep), pos, quat, False)
  assert not bool(fail) and not bool(succ)
  pos, quat = _poses(ep, s1=(*TARGET, 0.0), s2=(0.5, -0.05, 0.0), s3=(0.5, -0.12, 0.0))
  _, succ, fail = f(ep, st, pos, quat, False)
  assert bool(fail) and not bool(succ)


def test_out_of_workspace_inclusive_and_first_only(ev):
  ep = _episode([(1, TARGET, 0.0, 0.0, False), (2, (0.5, -0.1), 0.0, 0.0, False)],
                distractor_slots=())
  first, every = ev("F", True), ev("F", False)
  for x, want in ((0.25, False), (0.2499, True)):
    pos, quat = _poses(ep, s1=(x, 0.0, 0.0))
    _, _, fail = first(ep, base.init_state(ep), pos, quat, False)
    assert bool(fail) == want, x
  pos, quat = _poses(ep, s2=(0.5, 0.5001, 0.0))  # the second goal's object is out
  assert not bool(first(ep, base.init_state(ep), pos, quat, False)[2])
  assert bool(every(ep, base.init_state(ep), pos, quat, False)[2])


def test_generic_oracle_lands_on_target_with_target_yaw():
  ep = _episode([(3, TARGET, 0.7, 2 * math.pi, False)], distractor_slots=())
  pos, quat = base.initial_object_pose(ep.layout)
  quat = quat.at[3].set(base.quat_of_yaw(-1.2))
  orc = jax.jit(base.oracle_generic)
  app = jax.jit(kinematic.apply_action)
  for i in range(5):
    a = orc(jax.random.PRNGKey(i), ep, base.init_state(ep), pos, quat)
    assert a.pose0_rotation.tolist() == [0.0, 0.0, 0.0, 1.0]
    assert np.all(np.asarray(a.pose1_position) >= [0.25, -0.5])
    npos, nquat = app(ep, pos, quat, a)
    np.testing.assert_allclose(np.asarray(npos[3, :2]), TARGET, atol=1e-5)
    dyaw = float(base.yaw_of_quat(nquat[3])) - 0.7
    assert abs(math.remainder(dyaw, 2 * math.pi)) < 1e-4
    np.testing.assert_array_equal(np.asarray(npos[1]), np.asarray(pos[1]))  # others untouched


def test_clip_action():
  a = base.Action(jnp.array([0.1, 0.9]), jnp.array([0.0, 0.0, 2.0, -3.0]), jnp.array([0.8, -0.6]),
                  jnp.zeros(4))
  c = base.clip_action(a)
  assert c.pose0_position.tolist() == [0.25, 0.5] and c.pose1_position.tolist() == [0.75, -0.5]
  assert c.pose0_rotation.tolist() == [0.0, 0.0, 1.0, -1.0]


def test_footprint_point_inside_footprint():
  f = jax.jit(jax.vmap(lambda k: base.footprint_point(k, LETTER_A, jnp.array([.0898, .1025, .0327]),
                                                       jnp.array([0.5, 0.1, 0.0]), 0.8)))
  pts = f(jax.random.split(jax.random.PRNGKey(0), 200))
  inside = jax.vmap(lambda p: base.footprint_contains(LETTER_A, jnp.array([.0898, .1025, .0327]),
                                                      jnp.array([0.5, 0.1, 0.0]), 0.8, p))(pts)
  assert bool(jnp.all(inside))
  assert float(jnp.std(pts[:, 0])) > 0.01  # spread over the footprint, not a fixed point


def test_geometry_size_matches_encyclopedia():
  for i, o in enumerate(enc.OBJECTS):
    s = tuple(0.5 * (a + b) for a, b in zip(o.size_low, o.size_high))
    np.testing.assert_allclose(np.asarray(base.geometry_size(i, jnp.array(s), (1.0, 1.0, 2.0))),
                               enc.geometry_size(o.name, s, (1.0, 1.0, 2.0)), rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# Free-space sampler.

def test_sampler_agrees_with_eroded_grid():
  sc = _scene()
  diag = math.hypot(0.144, 0.144)
  k = round(diag / pl.PIX)
  free = np.asarray(pl.erode_free(pl.occupancy(sc), k))
  looser = np.asarray(pl.erode_free(pl.occupancy(sc), k - 4))  # tolerate grazing cells
  f = jax.jit(jax.vmap(lambda key: pl.sample_free(base.Stream(key, 300), sc, diag)))
  xy, yaw, ok = f(jax.random.split(jax.random.PRNGKey(1), 256))
  assert bool(jnp.all(ok))
  v = np.round((np.asarray(xy[:, 0]) - 0.25) / pl.PIX).astype(int)
  u = np.round((np.asarray(xy[:, 1]) + 0.5) / pl.PIX).astype(int)
  assert looser[u, v].all()
  assert free[u, v].mean() > 0.97
  assert np.asarray(yaw).std() > 1.0  # uniform yaw in [0, 2π)
  # Uniform over the free cells: the mean lands near the free mask's centroid.
  uu, vv = np.nonzero(free)
  assert abs(u.mean() - uu.mean()) < 8 and abs(v.mean() - vv.mean()) < 5


def test_sampler_reports_failure_when_nothing_fits():
  xy, yaw, ok = jax.jit(lambda k: pl.sample_free(base.Stream(k, 300), _scene(), 0.6))(
      jax.random.PRNGKey(0))
  assert not bool(ok)


def test_keep_apart_rule_threshold():
  other = jnp.array([[0.5, 0.0]])
  osz = jnp.array([[0.1, 0.1, 0.0]])
  thr = 0.1 + 0.01  # max((0.1+0.1)/2, ...) + 0.01
  cand = jnp.array([[0.5 + thr - 1e-4, 0.0], [0.5 + thr + 1e-4, 0.0]])
  ok = pl.apart_ok(cand, jnp.array([0.1, 0.1, 0.0]), other, osz, jnp.array([True]))
  assert ok.tolist() == [False, True]


def test_stream_exhaustion_raises():
  rs = base.Stream(jax.random.PRNGKey(0), 4)
  rs.uniform((3,))
  with pytest.raises(base.TaskError, match="exhausted"):
    rs.uniform((2,))


# ---------------------------------------------------------------------------------------------
# Prompts, partitions, registry, seeds.

def test_prompt_pieces_and_placeholders():
  assert len(prompts.PLACEHOLDER_NAMES) == 42 and len(set(prompts.PLACEHOLDER_NAMES)) == 42
  p = "Put the less kobar {dragged_obj} into the {base_obj}."
  assert prompts.prompt_pieces(p) == [("text", "Put the less kobar "), ("image", "dragged_obj"),
                                      ("text", " into the "), ("image", "base_obj"), ("text", ".")]
  assert prompts.fill("Put the {adv}{novel_adj} x.", {"adv": "less ", "novel_adj": "dax"}) == \
      "Put the less dax x."
  with pytest.raises(ValueError, match="base_obj_1"):
    prompts.placeholder_id("nope")


def test_object_image_puts_vima_origin_at_centre():
  lay = prompts.object_image(BOWL, jnp.asarray(enc.OBJECTS[BOWL].extent), 5, gray=True)
  ref = base.ref_xy(lay.obj_type[0], lay.pos[0], lay.yaw[0])
  np.testing.assert_allclose(np.asarray(ref), [0.5, 0.0], atol=1e-6)
  assert int(lay.texture[0]) == enc.GRAY and abs(float(lay.yaw[0]) - math.pi / 2) < 1e-6
  assert lay.active.tolist() == [True] + [False] * 7


def test_partitions_levels_and_pools():
  P = partitions.PARTITIONS
  assert tuple(P) == partitions.LEVELS
  assert len(P["train"]) == 13 and P["L1"] == P["train"]
  assert len(P["L3"]) == 12 and "sweep_without_exceeding" not in P["L3"]
  assert set(P["L4"]) == {"sweep_without_touching", "novel_adj_and_noun", "follow_motion",
                          "same_texture"} and all(v == {} for v in P["L4"].values())
  vm = P["L2"]["visual_manipulation"]
  assert vm["possible_dragged_obj_texture"] == enc.COLOR_SET_2
  assert vm["possible_base_obj_texture"] == enc.COLOR_SET_1
  assert P["L2"]["novel_adj"]["possible_dragged_obj_texture"] == enc.COLOR_SUBSET_1_WITH_DARK
  assert P["L3"]["pick_in_order_then_restore"]["possible_base_obj"] == ("pallet",)
  for lv in ("train", "L1", "L2"):
    for kw in P[lv].values():
      assert not set(kw.get("possible_dragged_obj", ())) & set(enc.NOVEL_DRAGGED)
  ids = partitions.pool_ids("rotate", "L3")
  assert ids["possible_dragged_obj"].tolist() == [enc.object_index("letter R")]


def test_partition_errors_list_valid_names():
  with pytest.raises(ValueError, match="L1, L2"):
    partitions.level_kwargs("rotate", "L9")
  with pytest.raises(ValueError, match="visual_manipulation"):
    partitions.level_kwargs("nope", "train")
  with pytest.raises(ValueError, match="not part of level L4"):
    partitions.level_kwargs("rotate", "L4")


def test_registry():
  assert len(tasks.ALL_TASKS) == 17 and tasks.ALL_TASKS[0] == "visual_manipulation"
  assert tasks.ALL_TASKS[16] == "pick_in_order_then_restore"
  for n in ("visual_manipulation", "scene_understanding", "rotate", "rearrange",
            "rearrange_then_restore", "novel_adj", "novel_noun"):
    t = tasks.get_task(n)
    assert t.task_id == tasks.ALL_TASKS.index(n)
  with pytest.raises(ValueError, match="valid tasks: visual_manipulation, scene_understanding"):
    tasks.get_task("pour_tea")
  cfg = tasks.task_config("rotate", "L3")
  assert cfg.possible_dragged_obj == ("letter R",)


def test_episode_keys_are_data():
  k = partitions.episode_key("rotate", "L2", 7)
  assert np.array_equal(np.asarray(k), np.asarray(partitions.episode_key("rotate", "L2", 7)))
  others = [partitions.episode_key("rotate", "L2", 8), partitions.episode_key("rotate", "L1", 7),
            partitions.episode_key("twist", "L2", 7)]
  assert all(not np.array_equal(np.asarray(k), np.asarray(o)) for o in others)


def test_mixed_task_dispatch():
  """evaluate_any picks each env's own rule: Policy F (task 01) vs Policy A (task 03)."""
  goals = [(1, TARGET, 0.0, 0.0, False), (2, (0.5, -0.1), 0.0, 0.0, False)]
  eps = [_episode(goals), _episode(goals)]
  eps[1] = eps[1].replace(task_id=jnp.asarray(tasks.ALL_TASKS.index("rotate"), jnp.int32))
  ep = jax.tree.map(lambda *x: jnp.stack(x), *eps)
  pos, quat = jax.vmap(lambda e: _poses(e, s2=(0.5, -0.1, 0.0)))(ep)
  st = jax.vmap(tasks.init_state_any)(ep)
  st, succ, fail = jax.jit(jax.vmap(tasks.evaluate_any, (0, 0, 0, 0, None)))(ep, st, pos, quat,
                                                                               False)
  assert np.asarray(st.remaining[:, :2]).tolist() == [[True, True], [True, False]]
  assert not np.asarray(fail).any()
  a = jax.eval_shape(jax.vmap(tasks.oracle_any), jax.random.split(jax.random.PRNGKey(0), 2), ep,
                     st, pos, quat)  # traces every task's oracle; compiling them is not needed here
  assert a.pose1_position.shape == (2, 2) and a.pose1_rotation.shape == (2, 4)
