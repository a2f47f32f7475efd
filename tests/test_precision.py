"""Full float32 matmuls on the simulation side: every dot product traced by the IK, the primitives
(arm control, suction, MJX-JAX physics) and the 17 tasks' sample / evaluate / oracle carries
Precision.HIGHEST, so GPUs do not run them in TF32 (vimajax/numerics.py). Checked on the jaxprs:
tracing only, nothing is compiled (MJX-JAX's step takes ~30 s to trace here: marked slow).
"""
import jax
import jax.numpy as jnp
import pytest

from vimajax import ik
from vimajax import layout as L
from vimajax import primitives as P
from vimajax import tasks as T
from vimajax import world as W

DEFAULT = jax.lax.Precision.DEFAULT


def _subjaxprs(value):
  if hasattr(value, "eqns"):
    yield value
  elif hasattr(value, "jaxpr") and hasattr(value.jaxpr, "eqns"):
    yield value.jaxpr
  elif isinstance(value, (tuple, list)):
    for v in value:
      yield from _subjaxprs(v)


def reduced_precision_dots(jaxpr) -> list[str]:
  """The dot_generals in `jaxpr` (and every sub-jaxpr) left at the default precision (TF32 on
  GPUs), as strings. An explicit choice (HIGHEST; MJX's own HIGH, bf16x3 on GPUs) passes."""
  bad, stack = [], [jaxpr.jaxpr if hasattr(jaxpr, "jaxpr") else jaxpr]
  while stack:
    j = stack.pop()
    for eqn in j.eqns:
      prec = eqn.params.get("precision")
      if eqn.primitive.name == "dot_general" and (prec is None or DEFAULT in prec):
        shapes = [tuple(v.aval.shape) for v in eqn.invars]
        bad.append(f"{shapes} precision={eqn.params.get('precision')}")
      for p in eqn.params.values():
        stack.extend(_subjaxprs(p))
  return bad


def test_checker_sees_a_default_precision_dot():
  a = jnp.ones((4, 4))
  assert len(reduced_precision_dots(jax.make_jaxpr(lambda x: x @ x)(a))) == 1
  with jax.default_matmul_precision("highest"):
    assert reduced_precision_dots(jax.make_jaxpr(lambda x: x @ x)(a)) == []


def test_ik_solve_full_precision_under_a_default_caller():
  pos, yaw, q0 = jnp.zeros((8, 3)), jnp.zeros((8,)), jnp.zeros((8, 6))
  solve = jax.vmap(lambda p, y, q: ik.solve(p, y, q, refine_iters=2))
  with jax.default_matmul_precision("bfloat16"):  # Precision.DEFAULT: TF32 for float32 on GPUs
    jaxpr = jax.make_jaxpr(solve)(pos, yaw, q0)
  assert reduced_precision_dots(jaxpr) == []


@pytest.mark.parametrize("impl", [pytest.param("jax", marks=pytest.mark.slow), "warp"])
@pytest.mark.parametrize("kind", ["pick_place", "push"])
def test_primitive_full_precision(impl, kind):
  world = W.World(W.WorldConfig(impl=impl, num_slots=2, num_envs=2))
  lay = jax.tree_util.tree_map(lambda x: jnp.stack([x, x]), L.Layout.empty(2))
  lay = lay.replace(ee=jnp.full((2,), L.SPATULA if kind == "push" else L.SUCTION, jnp.int32))
  states = jax.eval_shape(world.batch_reset, lay)
  act = dict(pose0_position=jnp.zeros((2, 2)), pose0_rotation=jnp.zeros((2, 4)),
             pose1_position=jnp.zeros((2, 2)), pose1_rotation=jnp.zeros((2, 4)))
  jaxpr = jax.make_jaxpr(lambda s, a: P.batch_run(world, s, a, kind))(states, act)
  assert reduced_precision_dots(jaxpr) == []


def test_tasks_full_precision():
  """sample, evaluate and oracle of all 17 tasks (one lax.switch each holds every branch)."""
  name = T.ALL_TASKS[0]
  cfg = T.get_task(name).default_config()
  key = jax.random.key(0)
  bad = {}
  for n in T.ALL_TASKS:
    task = T.get_task(n)
    jp = jax.make_jaxpr(lambda k, t=task: t.sample(k, t.default_config()))(key)
    bad |= {f"{n}.sample": d for d in [reduced_precision_dots(jp)] if d}
  ep = jax.eval_shape(lambda k: T.get_task(name).sample(k, cfg), key)
  st = jax.eval_shape(T.init_state_any, ep)
  num = ep.sample_size.shape[0]
  pos, quat = jnp.zeros((num, 3)), jnp.zeros((num, 4))
  jp = jax.make_jaxpr(lambda e, s, p, q: T.evaluate_any(e, s, p, q, True))(ep, st, pos, quat)
  bad |= {"evaluate_any": d for d in [reduced_precision_dots(jp)] if d}
  jp = jax.make_jaxpr(T.oracle_any)(key, ep, st, pos, quat)
  bad |= {"oracle_any": d for d in [reduced_precision_dots(jp)] if d}
  assert bad == {}
