"""Task 13 `sweep_without_touching` (spec 7.13): push the quantified number of small blocks into
the three-sided rectangle without any swept block touching the short line in front of its
opening. End effector: spatula.

Geometry (easy): rectangle centre (0.39, 0), inside = zone x in (0.304, 0.476), y in (-0.15, 0.15);
line centre (0.496, 0), 0.04 x 0.1875. Rules as task 12 (`vimajax.tasks.sweeps`); both piles
spread over U[0, 0.18).

Oracle: the phase router of 7.13 on the block of the first pending goal -- in front of the line ->
sideways to the lane (0.623, ±0.19375); beside the line -> toward the robot (0.37, ±0.19375);
otherwise -> the rectangle centre (0.39, 0) (`oracle_vima`). Deviations as task 12
(`sweeps.SweepConfig`). The registry `oracle` also deviates: it takes the first pending block
(higher phase first) with a clean push (`sweep_oracle.choose_push`) among 12 targets per phase
(`sweep_geometry.CANDIDATES_13`): one where the block ends >= CLEARANCE (5 cm) from every other
movable block and >= LINE_MARGIN (3 cm) from the line (distractors as far from the zone). VIMA's
targets end every phase-3 block at (0.39, +-0.03) and every phase-2 block at one lane spot, so in
physics a later push shoved a placed block on (CPU, MJX-Warp: 49 of 160 episodes, up to 5 cm;
13 of 240 with these targets) or carried a parked one in. With the previous oracle (4 targets per phase,
no clearance) the H100 measured 93.7% (63 failures); with these targets 95.5% (45 failures; the CPU
did not reproduce them, 240 of 240 succeeded). 44 of the 45 were the turn onto a block just pushed
(`push_start`), so pose0 now lies up to 2 cm behind the block centre (not yet run on a GPU). The
45th (attempt 935) was a turned pending block 4.4 cm beside the push line, clipped and dragged
onto the line: clean pushes now use turned footprints (`sweep_push.footprint_reach`), and the
replayed step-1 state of that miss now gets the target (0.37, -0.234), not (0.37, -0.194). The
H200 then measured 94.2% (58 failures): 57 were the block just pushed flung out of the workspace
by the blade's move to the next start (a ~90 deg turn over it, not the descent), so the oracle
now prefers pushes whose move stays clear of it (`traverse_is_clear`). With that the H200 measured
97.2% (d3ef1d8, 28 failures, all a block out of the workspace under the blade's move between two
pushes: 14 the block just pushed, pushed again; 8 the block just pushed, passed on the way to
another; 3 the block about to be pushed; 3 another). Where no push is clear the oracle now takes
the target with the fewest crossings over a wider set of fitted last pushes
(`traverse_preference`). The H100 then measured 97.8% (a6b3c59, 22 failures, again all a pending
block flung out of the workspace under the blade's move between two pushes: 8 the block just
pushed, pushed again; 8 the block just pushed, passed; 3 the block about to be pushed; 3 another).
Whatever the oracle picks, the push primitive now makes such moves high: its approach rises to
`PrimitiveConfig.push_transfer_clear` (8 cm) over the highest top first wherever the move passes
over an object (`vimajax.control._push_approach`; CPU: the blade's lowest point over the block
2.9-3.1 -> 8.0-8.5 cm; not yet run on a GPU). With that the CPU (MJX-Warp, 80efec1) measured
99.5% (5 failures), then 99.8% (2) with the start rules below (c579698). Traced since: all 7
were the IK column of the push start changing branch in its last centimetre (a wrist flip or a
joint 2pi off below 1.5 cm, seeded from the previous push's end), so the arm whipped and the
blade came down on a block (`vimajax.motion._column`, now solved top down: CPU 100.0% on the same
1000 episodes; not yet run on a GPU). The start rules avoided 5 of them by changing the push
order, not by removing the cause; they are kept, as room for the blade's descent tolerance.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from vimajax.layout import SPATULA
from vimajax.tasks import base, sweep_geometry, sweep_oracle, sweep_push, sweeps

NAME = "sweep_without_touching"
EE = SPATULA
TEMPLATE = "Sweep {det} {swept_obj} into {bounds} without touching {constraint}."


@dataclasses.dataclass(frozen=True)
class Config(sweeps.SweepConfig):
  constraint_length: float = 0.75  # easy overrides the default 1
  oracle_max_steps: int = 14


def default_config() -> Config:
  return Config()


def sample(key, cfg: Config) -> base.Episode:
  return sweeps.sample_sweep(key, cfg, NAME, touching=True)


init_state = base.init_state
evaluate = sweeps.evaluate
constraint_check = sweeps.constraint_check


def _candidates(episode):
  del episode  # the router depends on the block's position only
  return sweeps.phase_candidates_13


# Deviation: a block with a clean push first, ending >= CLEARANCE from every other movable block
# (`sweep_oracle.push_is_clean`; in physics a block driven into one already placed shoves it on,
# and a block parked in the lane is carried in with the next) and with its sample points >=
# LINE_MARGIN from the line (distractors as far from the zone), among 12 targets per phase.
CLEARANCE = 0.05
LINE_MARGIN = 0.03
# Deviation: pose0 lies START_BACKOFFS[i] behind the block centre (along the push), the largest
# that keeps pose0 in the workspace and adds no object to the blade's corridor; the primitive adds
# its own 2 cm. VIMA's pose0 = the centre puts the blade face 1.75 cm from it, inside the corner
# of a block turned 10-80 deg (reach along d up to 2.12 cm), and the blade descends once within
# push_align_tol (1 cm) of its start. When the previous push turned ~90 deg on the same block
# (router phase 1 -> 2 and 2 -> 3) the blade arrives across the block from its last end, 2.5-4 cm
# from the centre, lands on it and flings it 15-40 cm out of the workspace: 44 of the H100's 45
# misses (MJX-Warp, 1000 L4 episodes, seed 7). 2 cm more puts the face >= 2.75 cm from the centre
# even 1 cm early. (The H200 then lost 57 of 1000 the same way: the cause was the blade's move to
# the start, not its descent; see `traverse_is_clear`. 4 cm keeps the blade's turn off the block
# for turns up to ~70 deg in `sweep_push.blade_traverse_gap`.)
START_BACKOFFS = (0.04, 0.03, 0.02, 0.015, 0.01, 0.005, 0.0)
# Deviation: the blade at its start (PUSH_BACKOFF behind pose0) keeps START_ROOM from every other
# movable object, where a backoff allows it. The corridor test alone let the largest backoff put
# the blade on the block behind: it keeps that block's centre out of the blade's path, not its
# footprint clear of the blade, so the blade could start 0.05 cm off it or over it (-0.16 cm), as
# in the 5 misses of the CPU physics run at 80efec1 (attempts 116, 209, 434, 571, 621: two pending
# blocks parked in the lane 5 cm apart, then the inner one pushed into the rectangle). Those misses
# were traced later to the push-start IK column's branch change (`vimajax.motion._column`), not to
# this geometry; the rules stay as the room the blade's descent needs.
# 1 cm is the push's descent tolerance (`PrimitiveConfig.push_align_tol`); the blade also stays
# OWN_ROOM off the block it pushes (a smaller backoff brings it nearer). Pending blocks also end
# PENDING_CLEARANCE apart, so that such a start exists (5 cm left 1-1.5 cm between two blocks for
# the 0.5 cm blade; 6.5 cm straight behind leaves both rooms at a 1 cm backoff).
START_ROOM = 0.01
OWN_ROOM = 0.005
PENDING_CLEARANCE = 0.065


def push_start(episode, obj_pos, obj_quat, slot, target):
  """pose0 [2] of the push of block `slot` to `target` [2]: the block centre moved back along
  the push by the largest START_BACKOFFS entry that stays in the workspace, leaves the set of
  blocks the kinematic push model carries (`sweeps.push_hits`, with the turned footprints of
  `sweep_push.footprint_reach` as in `sweep_oracle.push_is_clean`) unchanged and keeps the blade
  at its start START_ROOM clear of every other movable object and OWN_ROOM clear of the block
  (`sweep_push.blade_footprint_gap`); without such an entry, the largest of the first two kinds
  (0 always is)."""
  movable = episode.layout.active & ~episode.layout.fixed
  centre = obj_pos[slot, :2]
  d = sweep_push.push_direction(centre, target)
  reach = sweep_push.footprint_reach(obj_quat, d)
  hits = sweeps.push_hits(obj_pos, movable, centre, target, reach)
  backoffs = jnp.asarray(START_BACKOFFS, jnp.float32)
  others = movable & (jnp.arange(movable.shape[0]) != slot)

  def usable(k):
    p = centre - k * d
    inside = jnp.all(p >= jnp.asarray(sweeps.WS_LOW)) & jnp.all(p <= jnp.asarray(sweeps.WS_HIGH))
    return inside & jnp.all(sweeps.push_hits(obj_pos, movable, p, target, reach) == hits)

  def roomy(k):
    blade = centre - (k + sweep_push.PUSH_BACKOFF) * d
    gaps = jax.vmap(lambda xy, q: sweep_push.blade_footprint_gap(blade, d, xy, q))(
        obj_pos[:, :2], obj_quat)
    return jnp.all(~others | (gaps >= START_ROOM)) & (gaps[slot] >= OWN_ROOM)

  ok = jax.vmap(usable)(backoffs) | (backoffs == 0.0)
  room = ok & jax.vmap(roomy)(backoffs)
  ok = jnp.where(jnp.any(room), room, ok)
  return centre - backoffs[jnp.argmax(ok)] * d


# Deviation: prefer pushes whose approach does not take the blade over the block it has just
# pushed. The oracle keeps no memory, so `last_push` reads the last push off the state: a pushed
# block stops CARRY_SHORT (3.25 cm) before its target, so a block ~that far from one of the oracle's
# targets was pushed toward it, with the blade END_BACKOFF behind it. In MJX-Warp on the
# H200 (1000 L4 episodes, seed 7, oracle of 9b4f875) 57 of the 58 misses were this block flung
# 18-50 cm (out of the workspace) on the next push, along the blade's move to the new start: a
# ~90 deg turn on it (47 lane -> rectangle, 10 front -> lane), where the linear blend of centre and
# yaw takes the 5 cm blade over the block (`sweep_push.blade_traverse_gap` < 0 in all 58, and in
# all 45 of the H100's). The kinematic run of the same episodes (CPU) has 1333 such moves over the
# block just pushed and 804 clear of it (none of the GPU misses), 270 over another block (1 miss).
# With this preference (and the rows 12-15 of `CANDIDATES_13`) 160 moves over the block just
# pushed are left (kinematic, same episodes).
LAST_PUSH_TOL = 0.004  # m: a just-pushed block's distance to its target is this near the model's
LAST_PUSH_KEEP = 2  # fits kept: two targets 2 cm apart can both fit (then both are checked)
TRAVERSE_MARGIN = 0.003  # m: least xy gap between the blade's move and the block
MIN_TRAVEL = 0.05  # m: a preferred push moves its block this far (a block at its target stays)
# rad: the last push's direction is read off 3 cm of travel, and a few mm of sideways slide in
# physics turn it (H200 Records: 0.2 cm median, 0.7 cm 95th pct, 4-12 deg); near 90 deg that
# flips the way the primitive turns the blade (the shorter way), so the move must also be clear
# for directions 8 deg off (15 deg left 214 moves over the block in the kinematic run, 0 deg 105).
DIR_SLACK = np.array([-0.14, 0.0, 0.14], np.float32)
_ALL_TARGETS = np.concatenate([np.concatenate([c, c * np.float32([1, -1])])
                               for c in sweep_geometry.CANDIDATES_13])


def last_push(block_xy, block_quat):
  """See `_fits`: the LAST_PUSH_KEEP best."""
  return _fits(block_xy, block_quat, LAST_PUSH_KEEP)


def _fits(block_xy, block_quat, keep: int):
  """Which of the oracle's targets (any phase, either side, or straight along the block's own y)
  the last push of the block at block_xy [2] may have gone to, if it was pushed last: the
  `keep` best fits as (match [K], directions [K, 2]). Its distance to the target is
  CARRY_SHORT (the kinematic push) or, in physics, PUSH_SHORT - BLADE_HALF_THICK - its turned
  reach along the push (H200 Records: within -0.1..+0.2 cm of that for 5-95% of pushes)."""
  own = jnp.stack([jnp.float32(sweep_geometry.CANDIDATES_13[1][0, 0]), block_xy[1]])
  targets = jnp.concatenate([jnp.asarray(_ALL_TARGETS), own[None]])
  dirs = jax.vmap(lambda t: sweep_push.push_direction(block_xy, t))(targets)
  gap = jnp.linalg.norm(targets - block_xy, axis=-1)
  reach = jax.vmap(lambda d: sweep_push.footprint_reach(block_quat[None], d)[0])(dirs)
  physics = sweep_push.PUSH_SHORT - sweep_push.BLADE_HALF_THICK - reach
  miss = jnp.minimum(jnp.abs(gap - physics), jnp.abs(gap - sweep_push.CARRY_SHORT))
  best = jnp.argsort(miss)[:keep]
  return miss[best] < LAST_PUSH_TOL, dirs[best]


def traverse_is_clear(episode, obj_pos, obj_quat, slot, target):
  """Whether the push of block `slot` to `target` moves it at least MIN_TRAVEL and the blade,
  moving from where the last push left it to the start of this push, stays TRAVERSE_MARGIN clear
  of that block in xy, for every last push `last_push` finds (none: the block was not pushed
  last), and for those directions turned by DIR_SLACK. bool []."""
  match, dirs = last_push(obj_pos[slot, :2], obj_quat[slot])
  pose0 = push_start(episode, obj_pos, obj_quat, slot, target)
  c, s = jnp.cos(DIR_SLACK), jnp.sin(DIR_SLACK)
  turned = jnp.stack([c[None] * dirs[:, :1] - s[None] * dirs[:, 1:],
                      s[None] * dirs[:, :1] + c[None] * dirs[:, 1:]], -1)  # [K, R, 2]
  gaps = jax.vmap(jax.vmap(lambda d: sweep_push.blade_traverse_gap(
      obj_pos[slot, :2], obj_quat[slot], d, pose0, target)))(turned)
  clear = jnp.all(gaps > TRAVERSE_MARGIN, -1)
  travel = jnp.linalg.norm(target - obj_pos[slot, :2]) - sweep_push.CARRY_SHORT
  return (travel >= MIN_TRAVEL) & jnp.all(~match | clear)


# Where no push is clear, the target with the fewest crossings over a wider set of last pushes:
# up to FEWEST_KEEP fits (one per direction), turned by FEWEST_SLACK. H200, d3ef1d8, 1000 L4
# episodes, seed 7: 14 of the 28 misses were the block just pushed, pushed again with a 70-87 deg
# turn over it; 12 of them had no clear push (in 8 a second fit 25-180 deg off the recorded push
# rejected every target, in 4 none was clear) and took the first clean one, and 2 took one judged
# clear from a fit 13-15 deg off the recorded push. In a kinematic run (1000 episodes, the blade
# placed as in physics) moves over the block just pushed and pushed again went 125 -> 51.
FEWEST_KEEP = 4
FEWEST_SLACK = np.array([-0.26, -0.13, 0.0, 0.13, 0.26], np.float32)  # rad, +-15 deg


def own_crossings(episode, obj_pos, obj_quat, slot, target):
  """Of the last pushes of block `slot` itself that the wider set allows (see FEWEST_KEEP), how
  many leave the blade where its move to the start of the push to `target` comes within
  TRAVERSE_MARGIN of the block (`sweep_push.blade_traverse_gap`). int32 []."""
  match, dirs = _fits(obj_pos[slot, :2], obj_quat[slot], FEWEST_KEEP)
  # two targets in one direction (the lane spot and the block's own y) are one push
  match &= ~jnp.any((dirs @ dirs.T > np.cos(0.05)) & jnp.tri(FEWEST_KEEP, k=-1, dtype=bool), -1)
  pose0 = push_start(episode, obj_pos, obj_quat, slot, target)
  c, s = jnp.cos(FEWEST_SLACK), jnp.sin(FEWEST_SLACK)
  turned = jnp.stack([c[None] * dirs[:, :1] - s[None] * dirs[:, 1:],
                      s[None] * dirs[:, :1] + c[None] * dirs[:, 1:]], -1)  # [K, R, 2]
  gaps = jax.vmap(jax.vmap(lambda e: sweep_push.blade_traverse_gap(
      obj_pos[slot, :2], obj_quat[slot], e, pose0, target)))(turned)
  return jnp.sum(match[:, None] & (gaps <= TRAVERSE_MARGIN)).astype(jnp.int32)


def traverse_preference(episode, obj_pos, obj_quat, slot, target):
  """The oracle's `prefer`: 0 where `traverse_is_clear`, else -(1 + `own_crossings`) (-1e3 for a
  push that moves its block less than MIN_TRAVEL). float []."""
  travel = jnp.linalg.norm(target - obj_pos[slot, :2]) - sweep_push.CARRY_SHORT
  n = own_crossings(episode, obj_pos, obj_quat, slot, target).astype(jnp.float32)
  clear = traverse_is_clear(episode, obj_pos, obj_quat, slot, target)
  return jnp.where(travel < MIN_TRAVEL, -1e3, jnp.where(clear, 0.0, -1.0 - n))


oracle = sweep_oracle.make_oracle(_candidates, True, CLEARANCE, LINE_MARGIN, start=push_start,
                                  prefer=traverse_preference, pending_clearance=PENDING_CLEARANCE)


oracle_vima = sweep_oracle.make_oracle(_candidates, False)  # VIMA's: the first pending goal's block


def prompt(episode) -> str:
  return sweeps.prompt_text(episode, TEMPLATE)
