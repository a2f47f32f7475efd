"""Parameter init with few compiled subgraphs: `fast_init(model, key, example)`.

A jitted `model.init` compiles one random-number subgraph (threefry bits, the uniform/normal
transform, QR for orthogonal kernels) per parameter, ~470 for the 200M VIMA policy; XLA inlines
them all (~100k HLO instructions, ~2000 fusions), so its compile took 50-70 s on the CPU and
~107 s on an H200, while tracing takes ~2 s and the forward pass is dead code. `fast_init` draws
the same leaves with the same initializers, but every group of leaves sharing (initializer,
arguments) is ONE vmapped call: ~85 groups for every VIMA size (stacked layers collapse).
"""
from __future__ import annotations

import dataclasses
import functools
import types
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


def _frozen(v):
  """Hashable stand-in for an initializer's closure value / argument (equal -> same behaviour)."""
  from flax import linen as nn
  if isinstance(v, nn.Module):  # e.g. DenseGeneral's kernel_init_wrap closes over its module
    return ("module", type(v), tuple((f.name, _frozen(getattr(v, f.name)))
                                     for f in dataclasses.fields(v) if f.name not in ("parent", "name")))
  if isinstance(v, (types.FunctionType, functools.partial)) or callable(v) and not isinstance(v, type):
    return _init_signature(v)
  if isinstance(v, (tuple, list)):
    return (type(v), tuple(_frozen(x) for x in v))
  if isinstance(v, dict):
    return ("dict", tuple(sorted((k, _frozen(x)) for k, x in v.items())))
  if isinstance(v, np.ndarray):
    return ("ndarray", v.shape, str(v.dtype), v.tobytes())
  if isinstance(v, jax.Array):  # tracers included
    return ("id", id(v))
  return (type(v), repr(v))


def _init_signature(fn):
  """Code, closure cells and defaults of an initializer (functions recursively), so the closures
  one factory builds with equal arguments (nn.initializers.orthogonal(sqrt 2) in every MLP) match;
  any other callable by identity."""
  if isinstance(fn, types.FunctionType):
    cells = tuple(_frozen(c.cell_contents) for c in fn.__closure__ or ())
    return ("fn", fn.__code__, cells, _frozen(fn.__defaults__), _frozen(fn.__kwdefaults__))
  if isinstance(fn, functools.partial):
    return ("partial", _init_signature(fn.func), _frozen(fn.args), _frozen(fn.keywords))
  return ("id", id(fn))


def record_param_inits(model, key, example, **kw):
  """Traces `model.init(key, example, **kw)` abstractly (jax.eval_shape, no XLA) and records the
  initializer of every parameter -> (shapes of model.init's output, [(path, init_fn, args,
  kwargs)] sorted by path)."""
  from flax.core import scope as flax_scope
  calls, orig = [], flax_scope.Scope.param

  def param(self, name, init_fn, *args, unbox=True, **kwargs):
    if not self.has_variable("params", name) and self.is_mutable_collection("params"):
      calls.append((tuple(self.path) + (name,), init_fn, args, kwargs))
    return orig(self, name, init_fn, *args, unbox=unbox, **kwargs)

  flax_scope.Scope.param = param
  try:
    shapes = jax.eval_shape(lambda k, b: model.init(k, b, **kw), key, example)
  finally:
    flax_scope.Scope.param = orig
  return shapes, sorted(calls, key=lambda c: c[0])


class InitPlan(NamedTuple):
  """What `fast_init` draws: calls [(path, init_fn, args, kwargs)] sorted by path, groups (tuples of
  indices into calls sharing one initializer and its arguments), shapes (model.init's output)."""
  calls: list
  groups: list
  shapes: dict

  def draw(self, pkey, members):
    """The leaves calls[members] -> one stacked array; leaf i's key is fold_in(pkey, i)."""
    _, fn, args, kwargs = self.calls[members[0]]
    keys = jax.vmap(jax.random.fold_in, (None, 0))(pkey, jnp.asarray(members, jnp.uint32))
    return jax.vmap(lambda k: fn(k, *args, **kwargs))(keys)

  def assemble(self, stacks):
    """Stacks in group order -> {"params": nested dict} checked against model.init's shapes."""
    flat = {tuple(getattr(k, "key", k) for k in p): s
            for p, s in jax.tree_util.tree_leaves_with_path(self.shapes["params"])}
    tree = {}
    for members, vals in zip(self.groups, stacks):
      for j, i in enumerate(members):
        path, value, want = self.calls[i][0], vals[j], flat[self.calls[i][0]]
        if value.shape != want.shape or value.dtype != want.dtype:
          raise ValueError(f"{'/'.join(path)}: drew {value.shape} {value.dtype}, model.init makes "
                           f"{want.shape} {want.dtype}")
        node = tree
        for k in path[:-1]:
          node = node.setdefault(k, {})
        node[path[-1]] = value
    return {"params": tree}

  def draw_all(self, pkey):
    return self.assemble([self.draw(pkey, m) for m in self.groups])


def init_plan(model, key, example, **kw) -> InitPlan:
  """Records model.init's initializers (abstractly) and groups the equal ones.
  Raises ValueError when model.init would create anything but plain-array "params"."""
  shapes, calls = record_param_inits(model, key, example, **kw)
  if set(shapes) != {"params"}:
    raise ValueError(f"fast_init handles only 'params'; model.init creates {sorted(shapes)}")
  paths = {tuple(getattr(k, "key", k) for k in p)
           for p, _ in jax.tree_util.tree_leaves_with_path(shapes["params"])}
  if len(calls) != len(paths) or any(c[0] not in paths for c in calls):
    raise ValueError("recorded initializers do not match the parameter tree (boxed or shared params?)")
  groups = {}
  for i, (path, fn, args, kwargs) in enumerate(calls):
    groups.setdefault((_init_signature(fn), _frozen(args), _frozen(kwargs)), []).append(i)
  return InitPlan(calls, [tuple(m) for m in groups.values()], shapes)


def fast_init(model, key, example, *, out_shardings=None, plan: InitPlan | None = None, **kw):
  """`model.init(key, example, **kw)` ({"params": ...}) with few compiled subgraphs.

  Same tree, shapes, dtypes and per-leaf initializers as model.init; each leaf gets its own key
  (fold_in(params key, leaf index in path order)), so values differ from model.init's. Groups of
  equal (initializer, arguments) are drawn by one jax.vmap over their keys. Off the CPU: one jit
  (out_shardings as given). On the CPU one small jit per group, so no program holds two of the
  orthogonal inits' LAPACK QR calls (jaxlib 0.10 CPU deadlocks running them concurrently;
  shared/notes/stack-probe.md); shardings are then applied with device_put.
  key: a key, or a dict of rngs with "params" (the one the initializers use). plan: the
  `init_plan(model, key, example, **kw)` when the caller already has it (no second trace)."""
  plan = init_plan(model, key, example, **kw) if plan is None else plan
  pkey = key["params"] if isinstance(key, dict) else key
  if jax.default_backend() == "cpu":
    params = plan.assemble([_compile(jax.jit(plan.draw, static_argnums=1).lower(pkey, m))(pkey)
                            for m in plan.groups])
    return params if out_shardings is None else jax.device_put(params, out_shardings)
  return _compile(jax.jit(plan.draw_all, out_shardings=out_shardings).lower(pkey))(pkey)


# The init program runs once and briefly: LLVM optimisation level 0 compiles it ~2.5x faster (CPU:
# 33 -> 13 s for the 200M draw); a backend that rejects the option compiles it as usual.
INIT_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


def _compile(lowered):
  try:
    return lowered.compile(compiler_options=INIT_COMPILER_OPTIONS)
  except Exception:  # noqa: BLE001 -- option unknown to this backend/version
    return lowered.compile()
