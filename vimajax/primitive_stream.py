"""Continuous batching of primitives: T trials through N env slots in ONE `lax.while_loop`.

`primitives.batch_run` runs a batch until its slowest env is done (finished envs stand still),
so a batch of pick-places costs ~200 physics steps while one takes ~155 on average. Here each of
the N slots holds (trial index, world state, plan, controller); every iteration all slots tick
(one vmapped control + physics step, as in `batch_run`), and a slot whose primitive ended writes
its trial's outcome (object poses, `PrimitiveInfo`) at the trial's index and takes the next
unassigned trial: `world.reset(layout, world_id=slot)` (the slot keeps its MJX-Warp world id) and
a new plan. The loop ends when all T trials are written.

Refills are batched: every `refill_every` iterations (or at once when no slot is busy) up to
`lanes` ended slots are gathered, finished (`primitives._finish`), reset and re-planned as ONE
vmapped batch of `lanes` envs, and scattered back. A reset is a full forward pass on MJX-Warp, so
resetting all N slots every step would cost about as much as the physics; the lanes bound it to
~lanes / (N * refill_every) of that. An ended slot waits at most `refill_every` steps (standing
still) or, when more than `lanes` slots end at once, until the next refill. Trial outcomes do not
depend on either setting: each trial starts from its own reset, as in `batch_run`.

`rounds=True` drops the `lax.cond`: the loop body is `refill_every` ticks then one refill, always
(with `lanes` = N every Warp call then has the world's full batch). That is the form to use when
the cond-guarded refill is slow on a backend (the stream stalled on MJX-Warp on an H100, cause
unconfirmed); it costs one reset pass per `refill_every` steps even when no slot ended.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from vimajax.motion import PrimitiveConfig
from vimajax.numerics import full_precision
from vimajax.primitives import (KINDS, PrimitiveInfo, _finish, _live, _start, _tick,
                                batch_contacts, with_model)
from vimajax.shared_contacts import per_env_leaf


def default_lanes(num_envs: int, refill_every: int) -> int:
  """Refill lanes: ~3x the slots that end per refill period at ~150 steps per primitive (the
  first wave, when all slots started together, ends bunched), at least 4, at most N."""
  return min(num_envs, max(4, math.ceil(3 * refill_every * num_envs / 150)))


def _take(tree, idx, per_env):
  """Rows idx [R] of a batched tree [N] (shared leaves as they are). -> tree [R]."""
  return jax.tree_util.tree_map_with_path(lambda p, x: x[idx] if per_env(p) else x, tree)


def _put(base, idx, new):
  """base [N] with rows idx [R] set to new [R]; an index >= N is dropped (plans, controllers;
  world states go through `World.put_batch`, which also moves MJX-Warp's shared contacts)."""
  return jax.tree.map(lambda b, n: b.at[idx].set(n, mode="drop"), base, new)


def _check(world, layouts, actions, kind, num_envs, refill_every, lanes):
  if kind not in KINDS:
    raise ValueError(f"unknown primitive {kind!r}; valid: {', '.join(KINDS)}")
  t = layouts.obj_type.shape[0]
  sizes = {k: jnp.shape(v)[0] for k, v in actions.items()}
  if any(s != t for s in sizes.values()):
    raise ValueError(f"layouts have {t} trials but actions {sizes}: the leading axes must match")
  if world.config.impl == "warp" and num_envs != world.config.num_envs:
    raise ValueError(f"on MJX-Warp the slots must be WorldConfig.num_envs = "
                     f"{world.config.num_envs}; got num_envs={num_envs}")
  if not 1 <= num_envs <= t:
    raise ValueError(f"need 1 <= num_envs (slots) <= trials; got {num_envs} slots for {t} "
                     f"trials (valid: a trial axis T >= N; use primitives.batch_run for T < N)")
  if refill_every < 1 or not 1 <= lanes <= num_envs:
    raise ValueError(f"need refill_every >= 1 and 1 <= lanes <= num_envs ({num_envs}); got "
                     f"refill_every={refill_every}, lanes={lanes}")


@full_precision
def stream_run(world, layouts, actions: dict, kind: str = "pick_place",
               cfg: PrimitiveConfig = PrimitiveConfig(), num_envs: int | None = None,
               refill_every: int = 8, lanes: int | None = None, rounds: bool = False):
  """Runs T primitives (one per trial) through N env slots (jittable; works on MJX-JAX and
  MJX-Warp). layouts: Layout [T, ...]; actions: dict of [T, ...] (as `batch_run`); N =
  `num_envs`, by default (and on MJX-Warp necessarily) `world.config.num_envs`; T >= N.
  `refill_every` / `lanes` (default `default_lanes`) / `rounds`: see the module docstring.

  Returns ((pos [T, S, 3], quat [T, S, 4] wxyz): each trial's final object poses
  (`world.object_poses`), PrimitiveInfo [T]), equal to running the trials with `batch_run`. A
  trial's env is reset when its physics went non-finite (`primitives._finish`)."""
  n = world.config.num_envs if num_envs is None else num_envs
  lanes = default_lanes(n, refill_every) if lanes is None else lanes
  _check(world, layouts, actions, kind, n, refill_every, lanes)
  t = layouts.obj_type.shape[0]
  cfg = with_model(cfg, world.m, world.ix.arm_dof)
  per_env, always = per_env_leaf(world.config.impl), (lambda p: True)
  trial = lambda tree, i: jax.tree.map(lambda x: x[i], tree)
  start = jax.vmap(lambda s, a: _start(world, cfg, kind, s, a))
  reset = jax.vmap(lambda lay, i: world.reset(lay, world_id=i))
  tick = jax.vmap(lambda p, s, c, m: _tick(world, cfg, kind, p, s, c, True, m))
  finish = jax.vmap(lambda p, s, c: _finish(world, cfg, p, s, s, c))

  slots = jnp.arange(n, dtype=jnp.int32)
  states = reset(trial(layouts, slots), slots)
  plans, ctrls = start(states, trial(actions, slots))
  s_num = world.ix.num_slots
  out = dict(pos=jnp.zeros((t, s_num, 3)), quat=jnp.zeros((t, s_num, 4)),
             info=PrimitiveInfo(settled=jnp.zeros(t, bool), failed=jnp.ones(t, bool),
                                grasped=jnp.zeros(t, bool), steps=jnp.full(t, -1, jnp.int32)))
  # carry: states, plans, ctrls [N]; tid int32 [N] trial of each slot (-1: idle, trials all
  # taken); next int32 [] first unassigned trial; it int32 [] iterations; out [T].
  carry0 = (states, plans, ctrls, slots, jnp.int32(n), jnp.int32(0), out)

  def refill(c):
    states, plans, ctrls, tid, nxt, it, out = c
    ended = (tid >= 0) & ~_live(cfg, ctrls)
    idx = jnp.nonzero(ended, size=lanes, fill_value=n)[0].astype(jnp.int32)  # [R]
    valid = idx < n
    ic = jnp.minimum(idx, n - 1)
    st_done, info = finish(_take(plans, ic, always), _take(states, ic, per_env),
                           _take(ctrls, ic, always))
    pos, quat = jax.vmap(world.object_poses)(st_done)
    where = jnp.where(valid, tid[ic], t)  # trial rows to write (t: dropped)
    new = dict(pos=pos, quat=quat, info=info)
    out = jax.tree.map(lambda o, v: o.at[where].set(v, mode="drop"), out, new)
    new_t = nxt + jnp.cumsum(valid) - 1
    take = valid & (new_t < t)
    nt = jnp.minimum(new_t, t - 1)
    fresh = reset(trial(layouts, nt), ic)
    plan_n, ctrl_n = start(fresh, trial(actions, nt))
    put = jnp.where(take, idx, n)
    states = world.put_batch(states, put, fresh)
    plans, ctrls = _put(plans, put, plan_n), _put(ctrls, put, ctrl_n)
    tid = tid.at[idx].set(jnp.where(take, new_t, -1), mode="drop")
    return states, plans, ctrls, tid, nxt + jnp.sum(take, dtype=jnp.int32), it, out

  def step(c):
    states, plans, ctrls, tid, nxt, it, out = c
    states, ctrls = tick(plans, states, ctrls, batch_contacts(world, states))
    return states, plans, ctrls, tid, nxt, it + 1, out

  def body(c):
    if rounds:
      return refill(jax.lax.fori_loop(0, refill_every, lambda _, x: step(x), c))
    states, plans, ctrls, tid, nxt, it, out = step(c)
    ended = (tid >= 0) & ~_live(cfg, ctrls)
    busy = jnp.any((tid >= 0) & _live(cfg, ctrls))
    due = jnp.any(ended) & ((it % refill_every == 0) | ~busy)
    return jax.lax.cond(due, refill, lambda x: x, (states, plans, ctrls, tid, nxt, it, out))

  # A trial whose plan failed (NaN action, unreachable) is done at once: it stands still until the
  # next refill writes it.
  out = jax.lax.while_loop(lambda c: jnp.any(c[3] >= 0), body, carry0)[-1]
  return (out["pos"], out["quat"]), out["info"]
