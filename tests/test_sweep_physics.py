"""Task 12's oracle through the physics primitives (MJX-Warp on this CPU): the episodes that failed
before the oracle kept pushed blocks clear of placed ones.

On the H100 the oracle scored 98.2% on sweep_without_exceeding over 1000 episodes; on this CPU the
same benchmark (benchmarks.oracles, seed 7) failed attempts 31, 79, 88 and 91 of the first 100.
Each time, three blocks were required, and a later push drove its block into one already in the
zone, which shoved that one onto the line. `sweep_oracle.push_is_clean(..., clearance)` now
rejects such targets. This test replays two of those episodes in data-generation mode. It is
`slow` (~45-70 s of MJX-Warp physics on 2 cores; CI kept under 30 min): run it with -m slow.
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


@pytest.mark.slow
def test_oracle_keeps_placed_blocks_off_the_line():
  n = len(SHOVED)
  ts = R.TaskSet([TASK], LEVEL, bonus_steps=0, construction_limit=False)
  keys = jnp.asarray(request_keys([(TASK, a, ORACLE_SEED) for a in SHOVED], LEVEL))
  eps = R.make_sampler(ts)(keys, jnp.full(n, ts.task_id(TASK), jnp.int32))
  assert np.asarray(eps.ok).all()
  assert (np.asarray(eps.params)[:, sweeps.P_REQUIRED] == 3).all()  # the failing kind
  world = World(WorldConfig(impl="warp", num_envs=n))
  roll = R.make_rollout(ts, oracle_policy(ts), R.PhysicsExecutor(world), include_oracle_goals=True)
  rec = jax.device_get(roll(eps, None, jax.vmap(lambda k: jax.random.fold_in(k, 0x5EED))(keys)))
  assert np.asarray(rec.final_success).all() and not np.asarray(rec.final_failure).any(), (
      np.asarray(rec.failure), np.asarray(rec.steps))
  # Every required block ends in the zone, and no swept block on the line.
  for j in range(n):
    ep = jax.tree.map(lambda x: x[j], eps)
    pos = jnp.asarray(rec.obj_pos[j][int(rec.steps[j])])
    quat = jnp.asarray(rec.obj_quat[j][int(rec.steps[j])])
    on_line = sweeps.any_in_box(pos[sweeps.SWEPT], quat[sweeps.SWEPT], sweeps.line_box(ep))
    assert not np.asarray(on_line & ep.layout.active[sweeps.SWEPT]).any()
