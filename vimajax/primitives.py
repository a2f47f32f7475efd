"""VIMA-Bench action primitives (spec §1.5, §1.6): suction pick-place and spatula push.

`run` / `pick_place` / `push` work on ONE env; `batch_run` is the batched form (a while_loop over a
vmapped step, early exit when every env is done), the one that works on MJX-Warp;
`batch_run_mixed` runs a batch whose envs have different primitives (a kind per env) in ONE such
loop. Plans and controllers live in `vimajax.motion` / `vimajax.control`.

Each primitive is one bounded loop over physics steps (pick-place: `max_steps` 200, issue 3's
budget; it takes 125-197, mean ~155. Push: `push_max_steps` 240, as a push of 40 cm takes ~200 steps
and one of 50 cm ~235). Before the loop it clips the action to the bounds (§1.5, §9.4) and solves
the closed-form IK for joint *waypoints* (vertical columns over the pick / place points, the push
segment); afterwards it only interpolates between them in joint space. Per step a controller
(`vimajax.motion`) reads a `Sense` of the state (contacts, heights, tip xy, object speeds) and sets
the joint targets, with velocity and acceleration feed-forward (arm mass matrix / kp, plus the held
object's 1 kg m^2 yaw inertia); the world integrates one physics step.

Pick-place (stages):
  A  approach: joint blend to the pick column, the tip down to a hover height over the pick
     point; once the tip is within 1 mm of it, down with braking towards the expected top until
     the suction tip touches anything; attach (only a movable object is held). The cup is round,
     so the pick keeps the tool's current yaw and the carry turns by wrap(yaw1 - yaw0).
  B  lift 1 cm, blend to the place column at the hover height (clear of every object); once the
     tip is over the place point and the held object has stopped swinging, down until it touches.
  P  rest there until the object is still (spin, speed), release.
  C  retreat upwards while the objects settle (speed < 5e-3 m/s, §1.6); then done.
Deadlines keep the pick-place within `max_steps`: the two blends together last at most
`blend_budget` steps (a longer pair runs faster), and the waits end at step deadlines (B's swing
wait at `descent_deadline`, P's rest at `release_deadline`, C's settling at `settle_deadline`;
`settled` reports whether the objects did). Without them long moves with big turns took up to ~230.
Vertical motion has bounded speed and acceleration (`_track`): a step in speed kicks the servos.
Push: A as above over p0 - 2 cm d, down to 5 mm, blade yaw atan2(d) (or + pi, the same blade,
whichever is nearer the tool's yaw); a straight push at 5 mm to p1 - 5 cm d with a trapezoidal
speed that also slows to meet each object ahead at 0.3 m/s; C back off 6 mm, lift and settle.

A failed primitive (unreachable waypoint, NaN action, NaN physics, step bound reached) sets
`failed`; an env whose physics went non-finite is reset to its layout (arm at home).

The controller's `Sense` of the world (`sense`, `make_sense`) lives in `vimajax.primitive_sense`,
`with_model` (the config's model-derived gains and feed-forward) in `vimajax.primitive_model`; this
module re-exports them.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from vimajax.control import control_pick_place, control_push  # noqa: F401
from vimajax.motion import (PICK, POS_HIGH, POS_LOW, PUSH, Ctrl, Plan, PrimitiveConfig,  # noqa: F401
                            Sense, clip_action, init_ctrl, plan_pick_place, plan_push, step_limit)
from vimajax.numerics import full_precision
from vimajax.primitive_model import _INERTIA_CACHE, _arm_inertia, _tool_yaw, with_model  # noqa: F401
from vimajax.primitive_sense import _half_height, _yaw, make_sense, sense  # noqa: F401


@struct.dataclass
class PrimitiveInfo:
  settled: jnp.ndarray  # bool [] objects still (< 5e-3 m/s) at the end
  failed: jnp.ndarray  # bool []
  grasped: jnp.ndarray  # bool [] suction held an object (pick-place)
  steps: jnp.ndarray  # int32 [] physics steps spent


# ------------------------------------------------------------------------------------ world loop
def _suction(world, st, attach, slot, release):
  """Applies the controller's attach / release to the world's weld hook, per env, by select."""
  a = world.attach(st, slot)
  pick = lambda x, y, f: jax.tree_util.tree_map(lambda p, q: jnp.where(f, p, q), x, y)
  st = st.replace(data=st.data.replace(eq_active=jnp.where(attach, a.data.eq_active,
                                                             st.data.eq_active)),
                  held=jnp.where(attach, a.held, st.held),
                  held_rel=pick(a.held_rel, st.held_rel, attach))
  r = world.release(st)
  # The cup lets go of a still object: its spin is zeroed, since with VIMA's 1 kg m^2 inertia a
  # residual spin of the carry would otherwise never decay.
  dof = jnp.asarray(world.ix.slot_dof)[jnp.maximum(st.held, 0), 3:]
  qvel = st.data.qvel.at[dof].set(jnp.where(release & (st.held >= 0), 0.0, st.data.qvel[dof]))
  return st.replace(data=st.data.replace(eq_active=jnp.where(release, r.data.eq_active,
                                                             st.data.eq_active), qvel=qvel),
                    held=jnp.where(release, r.held, st.held))


KINDS = {"pick_place": (plan_pick_place, control_pick_place),
         "push": (plan_push, control_push)}
KIND_IDS = {"pick_place": PICK, "push": PUSH}  # per-env kind codes of `batch_run_mixed`


def _merge(base, other, take):
  """Per-env select of WorldStates: `other` where take, else `base`. MJX-Warp keeps its contact
  buffer unbatched (one for all worlds): Data is merged with `Data.where`, which keeps `base`'s
  buffer; a tree map would broadcast it and break the next Warp call."""
  pick = lambda a, b: jnp.where(take, a, b)
  return base.replace(data=base.data.where(take, other.data),
                      layout=jax.tree_util.tree_map(pick, other.layout, base.layout),
                      hold_qpos=pick(other.hold_qpos, base.hold_qpos),
                      held=pick(other.held, base.held),
                      held_rel=pick(other.held_rel, base.held_rel),
                      world_id=pick(other.world_id, base.world_id))


def _start(world, cfg, kind, state, action):
  """Plan and initial controller of one env. -> (Plan, Ctrl)."""
  planner, _ = KINDS[kind]
  d = state.data
  q_start = jnp.where(jnp.all(jnp.isfinite(d.ctrl)), d.ctrl, d.qpos[jnp.asarray(world.ix.arm_qpos)])
  plan = planner(cfg, action, q_start)
  top = cfg.top_height if plan.kind == PICK else cfg.push_top_height
  return plan, init_ctrl(plan, q_start, world.tool_tip_pose(state)[0][2], top,
                         step_limit(cfg, plan.kind))


def _live(cfg, c):
  """Still running: not done and within its kind's step bound (`Ctrl.limit`)."""
  return ~c.done & (c.steps < c.limit)


def batch_contacts(world, states):
  """bool [N, S + 2, S + 2]: `world.contacts` of every env of a batch. On MJX-Warp the world builds
  the matrices of all worlds in one pass over the shared contact buffer (vmap leaves it
  unbatched), so this costs one scatter per step, not N scans of the buffer."""
  return jax.vmap(world.contacts)(states)


def _tick(world, cfg, kind, plan, st, c, freeze: bool, contacts=None):
  """One control + physics step of one env (kind: a KINDS name, or "mixed" with a MixedPlan).
  With `freeze`, an env already done is left as is."""
  control = _CONTROLS[kind]
  sn = sense(world, st, contacts)
  c2, ctrl, att, slot, rel = control(cfg, plan, c, sn)
  st2 = world.step(_suction(world, st, att, slot, rel), ctrl)
  c2 = c2.replace(done=c2.done | sn.bad, failed=c2.failed | sn.bad)
  if not freeze:
    return st2, c2
  on = _live(cfg, c)
  return _merge(st2, st, ~on), jax.tree_util.tree_map(lambda a, b: jnp.where(on, a, b), c2, c)


def _outcome(world, cfg, plan, st, c):
  """Of one env at the end of its primitive: (bad: its physics went non-finite, so it is to be
  reset; PrimitiveInfo)."""
  sn = sense(world, st)
  bad = sn.bad | (c.failed & plan.ok)  # a NaN met inside the loop: that env is reset
  info = PrimitiveInfo(settled=sn.speed < cfg.settle_speed, failed=c.failed | ~c.done | sn.bad,
                       grasped=c.grasped, steps=c.steps)
  return bad, info


def _finish(world, cfg, plan, state0, st, c):
  """Resets an env whose physics went non-finite; the info. -> (WorldState, PrimitiveInfo)."""
  bad, info = _outcome(world, cfg, plan, st, c)
  fresh = world.reset(state0.layout, world_id=state0.world_id)
  return _merge(st, fresh, bad), info


def _finish_batch(world, cfg, plan, states0, st, c):
  """`_finish` of a batch [N]: a reset env also takes its reset's entries of MJX-Warp's shared
  contact buffer (`World.select_batch`), so the next primitive's first tick does not sense the
  contacts of its broken state. -> (WorldState [N], PrimitiveInfo [N])."""
  bad, info = jax.vmap(lambda p, s, cc: _outcome(world, cfg, p, s, cc))(plan, st, c)
  fresh = jax.vmap(lambda s0: world.reset(s0.layout, world_id=s0.world_id))(states0)
  return world.select_batch(bad, fresh, st), info


@full_precision
def run(world, state, action: dict, kind: str = "pick_place",
        cfg: PrimitiveConfig = PrimitiveConfig(), loop: str = "while"):
  """One primitive on ONE env. -> (WorldState, PrimitiveInfo).

  loop "while": a `lax.while_loop` that ends when the primitive does (MJX-JAX; under vmap it runs
  until every env is done). "scan": a fixed scan of the kind's step bound in which a finished env
  stands still: the form that also works inside `vmap` on MJX-Warp, whose unbatched contact buffer
  cannot pass through a vmapped while_loop. For batches prefer `batch_run` (early exit, both
  backends)."""
  if kind not in KINDS:
    raise ValueError(f"unknown primitive {kind!r}; valid: {', '.join(KINDS)}")
  if loop not in ("while", "scan"):
    raise ValueError(f"unknown loop {loop!r}; valid: while, scan")
  cfg = with_model(cfg, world.m, world.ix.arm_dof)
  plan, c0 = _start(world, cfg, kind, state, action)
  if loop == "while":
    st, c = jax.lax.while_loop(lambda x: _live(cfg, x[1]),
                               lambda x: _tick(world, cfg, kind, plan, *x, freeze=False),
                               (state, c0))
  else:
    (st, c), _ = jax.lax.scan(lambda x, _: (_tick(world, cfg, kind, plan, *x, freeze=True), None),
                              (state, c0), None, length=step_limit(cfg, KIND_IDS[kind]))
  return _finish(world, cfg, plan, state, st, c)


@full_precision
def batch_run(world, states, actions: dict, kind: str = "pick_place",
              cfg: PrimitiveConfig = PrimitiveConfig()):
  """One primitive on a batch of envs (leading axis N): a `lax.while_loop` over a vmapped step
  that stops when every env is done; finished envs stand still. Works on MJX-JAX and MJX-Warp.
  -> (WorldState [N], PrimitiveInfo [N])."""
  if kind not in KINDS:
    raise ValueError(f"unknown primitive {kind!r}; valid: {', '.join(KINDS)}")
  cfg = with_model(cfg, world.m, world.ix.arm_dof)
  plan, c0 = jax.vmap(lambda s, a: _start(world, cfg, kind, s, a))(states, actions)
  return _batch_loop(world, cfg, kind, plan, states, c0)


def _batch_loop(world, cfg, kind, plan, states, c0):
  """The while_loop of a batch (leading axis N) over a vmapped `_tick`, until every env is done;
  then `_finish_batch`. -> (WorldState [N], PrimitiveInfo [N])."""
  tick = jax.vmap(lambda p, s, c, m: _tick(world, cfg, kind, p, s, c, True, m))
  st, c = jax.lax.while_loop(lambda x: jnp.any(_live(cfg, x[1])),
                             lambda x: tick(plan, *x, batch_contacts(world, x[0])), (states, c0))
  return _finish_batch(world, cfg, plan, states, st, c)


# ------------------------------------------------------------------------------------ mixed kinds
def _select(take, a, b):
  """Pytree select of one env: a where take (bool []), else b."""
  return jax.tree_util.tree_map(lambda x, y: jnp.where(take, x, y), a, b)


@struct.dataclass
class MixedPlan:
  """Both plans of one env and its kind (`batch_run_mixed`)."""
  pick: Plan  # the pick-place plan
  push: Plan  # the push plan
  is_push: jnp.ndarray  # bool [] the env runs the push
  ok: jnp.ndarray  # bool [] its own kind's plan is ok (and the kind is PICK or PUSH)


def _control_mixed(cfg, plan: MixedPlan, c, sn):
  """One control step of an env of either kind: both controllers run, the env's own kind's output
  is kept. The push controller never attaches, so a push env's suction stays off exactly as
  under `batch_run(..., "push")`."""
  return _select(plan.is_push, control_push(cfg, plan.push, c, sn),
                 control_pick_place(cfg, plan.pick, c, sn))


_CONTROLS = {"pick_place": control_pick_place, "push": control_push, "mixed": _control_mixed}


def _start_mixed(world, cfg, state, action, kind):
  """Both plans of one env and the initial controller of its kind; a kind other than PICK / PUSH
  starts done and failed (it stands still). -> (MixedPlan, Ctrl)."""
  pp, cp = _start(world, cfg, "pick_place", state, action)
  pu, cu = _start(world, cfg, "push", state, action)
  is_push = kind == PUSH
  valid = is_push | (kind == PICK)
  c0 = _select(is_push, cu, cp)
  c0 = c0.replace(done=c0.done | ~valid, failed=c0.failed | ~valid)
  return MixedPlan(pp, pu, is_push, jnp.where(is_push, pu.ok, pp.ok) & valid), c0


def kind_ids(kinds) -> jnp.ndarray:
  """int32 [N] kind codes from names (sequence of "pick_place" / "push") or codes (PICK / PUSH).
  Concrete codes are checked here; traced ones are not (an env with another code fails)."""
  if isinstance(kinds, (list, tuple)) and kinds and all(isinstance(k, str) for k in kinds):
    bad = sorted(set(kinds) - set(KIND_IDS))
    if bad:
      raise ValueError(f"unknown primitive(s) {bad}; valid: {', '.join(KIND_IDS)}")
    return jnp.asarray([KIND_IDS[k] for k in kinds], jnp.int32)
  try:
    k = np.asarray(kinds)
  except jax.errors.TracerArrayConversionError:  # traced: checked per env inside the loop
    k = None
  if k is not None:
    if not np.issubdtype(k.dtype, np.integer) or not np.isin(k, (PICK, PUSH)).all():
      raise ValueError(f"kind codes must be integers PICK={PICK} (pick_place) or PUSH={PUSH} "
                       f"(push); got {k.tolist()}")
  return jnp.asarray(kinds, jnp.int32)


@full_precision
def batch_run_mixed(world, states, actions: dict, kinds,
                    cfg: PrimitiveConfig = PrimitiveConfig()):
  """A batch (leading axis N) whose envs run different primitives, in ONE while_loop: kinds
  int [N], PICK (pick-place) or PUSH per env (or names, see `kind_ids`). Each env is planned for
  both kinds and steered by its own kind's controller, so its trajectory and info are those of
  `batch_run(world, states, actions, <its kind>)`, but the loop runs max(steps) over the batch
  instead of max over the pick-place envs + max over the push envs. The NaN-action convention
  still holds (such an env fails at once and stands still). Works on MJX-JAX and MJX-Warp.
  -> (WorldState [N], PrimitiveInfo [N])."""
  kinds = kind_ids(kinds)
  n = states.held.shape[0]
  if kinds.shape != (n,):
    raise ValueError(f"kinds must have shape ({n},) (one per env); got {kinds.shape}")
  cfg = with_model(cfg, world.m, world.ix.arm_dof)
  plan, c0 = jax.vmap(lambda s, a, k: _start_mixed(world, cfg, s, a, k))(states, actions, kinds)
  return _batch_loop(world, cfg, "mixed", plan, states, c0)


def pick_place(world, state, action: dict, cfg: PrimitiveConfig = PrimitiveConfig(),
               loop: str = "while"):
  """Suction pick at pose0 and place at pose1 (§1.6). One env -> (WorldState, PrimitiveInfo)."""
  return run(world, state, action, "pick_place", cfg, loop)


def push(world, state, action: dict, cfg: PrimitiveConfig = PrimitiveConfig(), loop: str = "while"):
  """Spatula push from pose0 to pose1 (§1.6). One env -> (WorldState, PrimitiveInfo)."""
  return run(world, state, action, "push", cfg, loop)
