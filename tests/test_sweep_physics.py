"""The sweep oracles through the physics primitives (MJX-Warp on this CPU): episodes in which a
push drove its block into one already placed.

Task 12: on the H100 the oracle scored 98.2% on sweep_without_exceeding over 1000 episodes; on
this CPU the same benchmark (benchmarks.oracles, seed 7) failed attempts 31, 79, 88 and 91 of the
first 100. Each time, three blocks were required, and a later push drove its block into one
already in the zone, which shoved that one onto the line. `sweep_oracle.push_is_clean(...,
clearance)` now rejects such targets. The test replays two of those episodes in data-generation
mode.

Task 13: on the H100 the oracle scored 93.7% (63 of 1000 episodes failed, L4 group); on this CPU
none of 240 failed, so no failing episode can be replayed here. But in 49 of the first 160 a
later push drove its block into one already in the rectangle and shoved it on (up to 5 cm): all
phase-3 targets ended at (0.39, +-0.03), and blocks parked in the lane were carried in with the
next. The oracle now keeps each pushed block >= 5 cm from the others (and 3 cm from the line);
the test replays two episodes (L4 attempts 111 and 152) whose placed blocks the old oracle shoved
4.7 / 4.6 cm, and checks that placed blocks stay put (it fails with the old oracle).

Both are `slow` (~55 s of MJX-Warp physics together on 2 cores; CI kept under 30 min): run them
with -m slow.
"""
import os

os.environ.setdefault("MJX_WARP_ENABLED", "true")

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("warp")

from benchmarks.oracles import ORACLE_SEED
from vimajax import rollout as R
from vimajax.policy import oracle_policy
from vimajax.sim_source import request_keys
from vimajax.tasks import sweeps
from vimajax.world import World, WorldConfig

TASK, LEVEL = "sweep_without_exceeding", "train"
SHOVED = (31, 88)  # attempts that failed with the block-into-block push
TASK_13, LEVEL_13 = "sweep_without_touching", "L4"
SHOVED_13 = (111, 152)  # attempts whose placed blocks the old task-13 oracle shoved 4.6-4.7 cm
PLACED_MOVE = 0.01  # most a block entirely in the zone may move in a later step (m)


def _physics_rollout(task, level, attempts):
  """Oracle episodes of `attempts` (benchmarks.oracles' keys) through MJX-Warp physics in
  data-generation mode -> (episodes, Records) on the host."""
  n = len(attempts)
  ts = R.TaskSet([task], level, bonus_steps=0, construction_limit=False)
  keys = jnp.asarray(request_keys([(task, a, ORACLE_SEED) for a in attempts], level))
  eps = R.make_sampler(ts)(keys, jnp.full(n, ts.task_id(task), jnp.int32))
  assert np.asarray(eps.ok).all()
  world = World(WorldConfig(impl="warp", num_envs=n))
  roll = R.make_rollout(ts, oracle_policy(ts), R.PhysicsExecutor(world), include_oracle_goals=True)
  rec = jax.device_get(roll(eps, None, jax.vmap(lambda k: jax.random.fold_in(k, 0x5EED))(keys)))
  assert np.asarray(rec.final_success).all() and not np.asarray(rec.final_failure).any(), (
      np.asarray(rec.failure), np.asarray(rec.steps))
  return eps, rec


@pytest.mark.slow
def test_oracle_keeps_placed_blocks_off_the_line():
  eps, rec = _physics_rollout(TASK, LEVEL, SHOVED)
  n = len(SHOVED)
  assert (np.asarray(eps.params)[:, sweeps.P_REQUIRED] == 3).all()  # the failing kind
  # Every required block ends in the zone, and no swept block on the line.
  for j in range(n):
    ep = jax.tree.map(lambda x: x[j], eps)
    pos = jnp.asarray(rec.obj_pos[j][int(rec.steps[j])])
    quat = jnp.asarray(rec.obj_quat[j][int(rec.steps[j])])
    on_line = sweeps.any_in_box(pos[sweeps.SWEPT], quat[sweeps.SWEPT], sweeps.line_box(ep))
    assert not np.asarray(on_line & ep.layout.active[sweeps.SWEPT]).any()


@pytest.mark.slow
def test_touching_oracle_leaves_placed_blocks_in_place():
  eps, rec = _physics_rollout(TASK_13, LEVEL_13, SHOVED_13)
  for j in range(len(SHOVED_13)):
    ep = jax.tree.map(lambda x: x[j], eps)
    zone = sweeps.zone_box(ep)
    pos, quat = np.asarray(rec.obj_pos[j]), np.asarray(rec.obj_quat[j])
    for t in range(1, int(rec.steps[j]) + 1):
      placed = np.asarray(sweeps.all_in_zone(jnp.asarray(pos[t - 1, sweeps.SWEPT]),
                                             jnp.asarray(quat[t - 1, sweeps.SWEPT]), zone))
      moved = np.linalg.norm(pos[t, sweeps.SWEPT, :2] - pos[t - 1, sweeps.SWEPT, :2], axis=-1)
      assert not (placed & (moved > PLACED_MOVE)).any(), (SHOVED_13[j], t, moved)
    end = int(rec.steps[j])
    on_line = sweeps.any_in_box(jnp.asarray(pos[end, sweeps.SWEPT]),
                                jnp.asarray(quat[end, sweeps.SWEPT]), sweeps.line_box(ep))
    assert not np.asarray(on_line & ep.layout.active[sweeps.SWEPT]).any()
