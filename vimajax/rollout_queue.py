"""Episode-level continuous batching: R episodes through B env slots in ONE `lax.while_loop`.

`rollout.batched_rollout` runs B episodes in lockstep for `TaskSet.max_steps` scan steps, and every
step's primitive loop lasts as long as the slowest LIVE env while all B worlds are stepped. In a
mixed-task batch the slowest env is almost always an 8-step rearrange_then_restore, so a batch
costs ~max_steps primitives while the 13 training tasks average ~1.7 steps per episode (oracle
table of 2026-12-14): most of the physics is spent on envs that are already done.

Here each of the B slots holds one episode at a time. Every tick all busy slots act and execute
one step together (one `executor.execute` over the batch, as in the lockstep rollout); a slot whose
episode ended writes its outcome at the episode's row and takes the next unclaimed request (a
fresh `_start`: world reset with the slot's world id, task state, policy carry). The loop ends when
every request is written. Requests are claimed in `order` (longest step limit first by default,
which shortens the tail); the first `count` entries of `order` are run, the rest of the R rows are
padding and stay empty.

Cost: besides one `executor.execute` per tick, every tick runs `_start` (world reset, task state,
`policy.init_carry`) for all B slots and keeps it where a slot takes a request. A reset is one
forward pass (~1/150 of a primitive's physics) and the oracle's carry is free, but a learned
agent's `init_carry` encodes the prompt. `start_lanes=K` bounds that: at most K slots claim per
tick and only their carries are computed (gathered, then scattered back); a free slot past the K
lanes waits one tick. Set K near the number of episodes that end per tick (B / mean steps).

Each episode's result depends only on its own request: the same step keys (`rollout.step_key`),
the same reset, the same per-env physics as in `batched_rollout`, so the Records
equal the lockstep ones on every executed step (tests/test_rollout_queue.py). A slot that takes a
request also takes its reset's rows of MJX-Warp's shared contact buffer (`World.select_batch`):
with the old rows its first control tick sensed the previous episode's last contacts
(tests/test_queue_refill_physics.py). The fields past an
episode's last step follow the lockstep convention (success / failure latched, poses frozen,
acted False); the actions there are zeros (the lockstep rollout leaves garbage).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from vimajax import rollout as R
from vimajax.tasks import TaskError

DEFAULT_QUEUE = 4  # episodes per env slot per call where callers queue by default (physics)


def _rows(tree, idx):
  """Rows idx [B] of a per-request tree [R] (None stays None)."""
  return None if tree is None else jax.tree.map(lambda x: x[idx], tree)


def _select(executor, take, new, old):
  """Per slot: the carry `new` where take [B], else `old`. The exec state goes through
  `World.select_batch` with physics: MJX-Warp's contact buffer (one for all worlds) keeps old's
  contacts of the other slots and takes new's of the slots that start, so a refilled episode's
  first step does not sense the contacts of the slot's previous episode."""
  if isinstance(executor, R.PhysicsExecutor):
    es = executor.world.select_batch(take, new.es, old.es)
  else:
    es = R._where(take, new.es, old.es)
  return R._where(take, new.replace(es=None), old.replace(es=None)).replace(es=es)


def claim_order(taskset: R.TaskSet, task_ids, count):
  """Traced: the default `order`: the first `count` rows by step limit, longest first (stable),
  then the padding rows. task_ids int [R], count int [] -> int32 [R]."""
  lim = jax.vmap(taskset.limit)(task_ids)
  lim = jnp.where(jnp.arange(task_ids.shape[0]) < count, lim, -1)
  return jnp.argsort(-lim, stable=True).astype(jnp.int32)


def lane_starts(taskset, policy, executor, include_oracle_goals: bool):
  """(start_world, init_carry), both batched: `R._start` without the policy carry (the world
  reset and task state of every slot; its carry is None) and the policy carry alone, which the
  queue computes for the claiming lanes only (an agent's prompt encoding)."""
  no_carry = dataclasses.replace(policy, init_carry=lambda episode, prompt: None)
  start_world = jax.vmap(functools.partial(R._start, taskset, no_carry, executor,
                                           include_oracle_goals))
  return start_world, jax.vmap(policy.init_carry)


def queued_rollout(taskset: R.TaskSet, policy, executor, episodes, prompts, keys, count,
                   order=None, *, num_envs: int, observer=None,
                   include_oracle_goals: bool = False, start_lanes: int | None = None) -> R.Records:
  """R requests (leading axis R of episodes / prompts / keys) through `num_envs` slots.

  count: int32 [] how many entries of `order` to run (traced: padding rows cost nothing); order:
  int32 [R] permutation, the claim order (None: `claim_order`, whose first `count` entries are the
  first `count` rows). start_lanes: at most this many slots take a request per tick (None: all
  num_envs); the policy carry (`init_carry`, a prompt encoding for an agent) is then computed for
  those lanes only, gathered and scattered back, while the world reset still runs for every slot.
  A free slot beyond the lanes waits a tick; the Records do not change. -> Records [R] (rows
  never claimed: zeros)."""
  if policy.needs_images and observer is None:
    raise TaskError(f"policy {policy.name!r} needs images: pass an observer")
  n_req = episodes.task_id.shape[0]
  b = num_envs
  if not 1 <= b <= n_req:
    raise TaskError(f"need 1 <= num_envs <= requests; got num_envs={b}, {n_req} requests")
  refill = n_req > b  # static: with one request per slot this is lockstep that stops early
  lanes = b if start_lanes is None else start_lanes
  if not 1 <= lanes <= b:
    raise TaskError(f"start_lanes must be in 1..num_envs={b}; got {start_lanes}")
  inc, t_max = include_oracle_goals, taskset.max_steps
  check = taskset.constraint_check
  slots = jnp.arange(b, dtype=jnp.int32)
  limits = jax.vmap(taskset.limit)(episodes.task_id)
  start = jax.vmap(functools.partial(R._start, taskset, policy, executor, inc))
  # with lanes: the fresh world for every slot, the policy carry for the claiming lanes only
  start_world, init_carry = lane_starts(taskset, policy, executor, inc)
  act = jax.vmap(functools.partial(R._act, policy, executor, observer))
  finish = jax.vmap(functools.partial(R._finish_step, taskset, executor, inc))
  poses = jax.vmap(executor.poses)
  step_key = jax.vmap(R.step_key)
  count = jnp.minimum(jnp.asarray(count, jnp.int32), n_req)
  if order is None:  # one request per slot: env b runs row b, as in `rollout.batched_rollout`
    order = claim_order(taskset, episodes.task_id, count) if refill else slots
  order = jnp.asarray(order, jnp.int32)

  first = jnp.where(slots < count, order[slots], -1)
  c0 = start(_rows(episodes, jnp.maximum(first, 0)), _rows(prompts, jnp.maximum(first, 0)), slots)
  c0 = c0.replace(done=first < 0)  # idle slots are done and stay so
  p0, q0 = poses(c0.es)
  drop = lambda rid: jnp.where(rid >= 0, rid, n_req)  # row to write (n_req: dropped)
  zeros = lambda x, lead: jnp.zeros(lead + x.shape[1:], x.dtype)
  a_like = jax.eval_shape(lambda: act(_rows(episodes, slots), c0, step_key(keys[:b], c0.steps))[1])
  out = dict(
      action=jax.tree.map(lambda x: jnp.zeros((n_req, t_max) + x.shape[1:], x.dtype), a_like),
      acted=jnp.zeros((n_req, t_max), bool), success=jnp.zeros((n_req, t_max), bool),
      failure=jnp.zeros((n_req, t_max), bool),
      obj_pos=zeros(p0, (n_req, t_max + 1)).at[drop(first), 0].set(p0, mode="drop"),
      obj_quat=zeros(q0, (n_req, t_max + 1)).at[drop(first), 0].set(q0, mode="drop"),
      succ=jnp.zeros(n_req, bool), fail=jnp.zeros(n_req, bool),
      steps=jnp.zeros(n_req, jnp.int32))
  # carry: c (_Carry [B]), rid int32 [B] request of each slot (-1: idle), nxt int32 [] next
  # position in `order`, out (rows [R]).
  carry0 = (c0, first, jnp.minimum(count, b), out)

  def body(carry):
    c, rid, nxt, out = carry
    rc = jnp.maximum(rid, 0)
    ep = _rows(episodes, rc)
    busy = (rid >= 0) & ~c.done
    pc2, a = act(ep, c, step_key(_rows(keys, rc), c.steps))
    es2, ts2 = executor.execute(c.es, ep, a, busy, c.ts, check)
    c2 = finish(ep, c, pc2, es2, ts2, limits[rc])
    p2, q2 = poses(c2.es)
    row, t = jnp.where(busy, rid, n_req), c.steps
    put = lambda o, v: o.at[row, t].set(v, mode="drop")
    out = dict(out, action=jax.tree.map(put, out["action"], a), acted=put(out["acted"], busy),
               success=put(out["success"], c2.succ), failure=put(out["failure"], c2.fail),
               obj_pos=out["obj_pos"].at[row, t + 1].set(p2, mode="drop"),
               obj_quat=out["obj_quat"].at[row, t + 1].set(q2, mode="drop"))
    ended = busy & c2.done
    row_e = jnp.where(ended, rid, n_req)
    out = dict(out, succ=out["succ"].at[row_e].set(c2.succ, mode="drop"),
               fail=out["fail"].at[row_e].set(c2.fail, mode="drop"),
               steps=out["steps"].at[row_e].set(c2.steps, mode="drop"))
    if not refill:  # one request per slot: nothing to claim
      return c2, jnp.where(ended, -1, rid), nxt, out
    # free slots (just ended, or waiting for a lane) take the next requests in `order`
    free = ended | (rid < 0)
    rank = jnp.cumsum(free, dtype=jnp.int32)
    pos = nxt + rank - 1
    take = free & (pos < count) & (rank <= lanes)
    new_rid = jnp.where(take, order[jnp.clip(pos, 0, n_req - 1)], -1)
    got = _rows(episodes, jnp.maximum(new_rid, 0)), _rows(prompts, jnp.maximum(new_rid, 0))
    if lanes == b:
      fresh = start(*got, slots)
    else:
      lane = jnp.nonzero(take, size=lanes, fill_value=b)[0]  # the claiming slots (b: none)
      lrid = jnp.maximum(new_rid[jnp.minimum(lane, b - 1)], 0)
      pc = init_carry(_rows(episodes, lrid), _rows(prompts, lrid))
      pc = jax.tree.map(lambda o, n: o.at[lane].set(n, mode="drop"), c2.pc, pc)
      fresh = start_world(*got, slots).replace(pc=pc)
    c3 = _select(executor, take, fresh, c2)
    pf, qf = poses(fresh.es)
    row_f = jnp.where(take, new_rid, n_req)
    out = dict(out, obj_pos=out["obj_pos"].at[row_f, 0].set(pf, mode="drop"),
               obj_quat=out["obj_quat"].at[row_f, 0].set(qf, mode="drop"))
    rid = jnp.where(free, new_rid, rid)
    return c3, rid, nxt + jnp.sum(take, dtype=jnp.int32), out

  more = lambda cr: jnp.any(cr[1] >= 0) | (cr[2] < count)
  out = jax.lax.while_loop(more, body, carry0)[-1]
  # past an episode's last step: latched flags and frozen poses, as in the lockstep scan
  steps = out["steps"]
  after = jnp.arange(t_max)[None, :] >= steps[:, None]  # [R, T]
  succ = jnp.where(after, out["succ"][:, None], out["success"])
  fail = jnp.where(after, out["fail"][:, None], out["failure"])
  last = lambda x: jnp.take_along_axis(x, steps[:, None, None, None], axis=1)  # [R, 1, S, k]
  frozen = (jnp.arange(t_max + 1)[None, :] > steps[:, None])[..., None, None]
  pos = jnp.where(frozen, last(out["obj_pos"]), out["obj_pos"])
  quat = jnp.where(frozen, last(out["obj_quat"]), out["obj_quat"])
  return R.Records(action=out["action"], acted=out["acted"], success=succ, failure=fail,
                   obj_pos=pos, obj_quat=quat, final_success=out["succ"],
                   final_failure=out["fail"], steps=steps,
                   truncated=~out["succ"] & ~out["fail"] & (steps >= limits), limit=limits)


def make_queued_rollout(taskset: R.TaskSet, policy, executor, *, num_envs: int, observer=None,
                        include_oracle_goals: bool = False, start_lanes: int | None = None):
  """The queued rollout compiled once per (R, num_envs): (episodes [R], prompts [R] or None,
  keys [R], count int32 [], order int32 [R] or None) -> Records [R]. Executor set-up as
  `make_rollout`."""
  executor = R.prepared_executor(taskset, executor)
  return jax.jit(functools.partial(queued_rollout, taskset, policy, executor, num_envs=num_envs,
                                   observer=observer, include_oracle_goals=include_oracle_goals,
                                   start_lanes=start_lanes))


def make_runner(taskset: R.TaskSet, policy, executor, *, num_envs: int, queue: int,
                observer=None, include_oracle_goals: bool = False,
                start_lanes: int | None = None):
  """What gen, the oracle table and the protocol call: (episodes, prompts, keys, count) for a call
  of num_envs x queue rows (padded; the first `count` are real) -> Records. queue > 1: the queued
  rollout (start_lanes: `queued_rollout`); queue 1: lockstep, one request per slot (the same
  while_loop without refills: it ends when the last env is done instead of after `max_steps`
  steps, and the padding rows are not run; Records as `rollout.batched_rollout`'s)."""
  if queue < 1:
    raise TaskError(f"queue must be >= 1 (episodes per env slot per call); got {queue}")
  run = make_queued_rollout(taskset, policy, executor, num_envs=num_envs, observer=observer,
                            include_oracle_goals=include_oracle_goals,
                            start_lanes=start_lanes if queue > 1 else None)
  return lambda episodes, prompts, keys, count: run(episodes, prompts, keys, jnp.int32(count))
