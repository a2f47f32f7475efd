"""The push-start column is one IK branch and one 2pi representative from its top down to below
the push height: the approach's descent interpolates it (`motion._at_height`) down to 5 mm, between
the 1.5 cm and -1 cm waypoints.

The three cases are failing pushes of CPU MJX-Warp task-13 oracle runs (q_start = the joint
reference the push began from, read off traced replays):
  487 step 8 (c4de51a): the -1 / -3 cm waypoints on the other wrist branch (q5 -pi/2 -> -3pi/2);
  912 step 7 (c4de51a): the -1 cm waypoint on the other wrist branch, -3 cm on q4 + 2pi;
  209 step 6 (80efec1): the -1 / -3 cm waypoints with q4 2pi off (-5.33 -> +0.90).
With every height seeded by q_start (before the top-down column) each fails: a joint step of
3.1-6.2 rad between two adjacent waypoints, 1.26-2.51 rad of reference change between 1.5 cm and
the 5 mm push height.
"""
import jax.numpy as jnp
import numpy as np
import pytest

from vimajax import motion

CASES = {
    "487": ([-3.0682849884033203, -1.2403689622879028, 1.8637983798980713, -5.335818767547607,
             -4.712389945983887, -4.016186714172363],
            [0.6775927543640137, 0.19148920476436615], [0.3700000047683716, 0.19374999403953552]),
    "912": ([-2.8087382316589355, -1.3666669130325317, 2.0358521938323975, -2.2399814128875732,
             -1.5707963705062866, -5.95033073425293],
            [0.4006861448287964, 0.21429546177387238], [0.38999998569488525, 0.0]),
    "209_80efec1": ([-3.914802074432373, -1.365919589996338, 2.0354833602905273,
                     -2.2403604984283447, -1.570797085762024, 5.509975910186768],
                    [0.39621520042419434, -0.22500461339950562], [0.36000001430511475, 0.0]),
}

@pytest.mark.parametrize("name", sorted(CASES))
def test_push_start_column_is_one_branch(name):
  q_start, p0, p1 = CASES[name]
  cfg = motion.PrimitiveConfig()
  ident = jnp.array([0.0, 0.0, 0.0, 1.0])
  action = dict(pose0_position=jnp.asarray(p0), pose0_rotation=ident,
                pose1_position=jnp.asarray(p1), pose1_rotation=ident)
  plan = motion.plan_push(cfg, action, jnp.asarray(q_start, jnp.float32))
  assert bool(plan.ok)
  col = np.asarray(plan.col0)
  steps = np.abs(np.diff(col, axis=0)).max(-1)  # per joint, between adjacent heights
  # Adjacent waypoints (<= 8 cm apart) of one branch differ by <= 0.4 rad here; a branch or 2pi
  # switch by >= 3.1 rad.
  assert steps.max() < 1.0, (name, np.round(steps, 2).tolist())
  at = lambda z: np.asarray(motion._at_height(cfg, plan.col0, jnp.float32(z)))
  jump = np.abs(at(cfg.push_height) - at(0.015)).max()
  assert jump < 0.1, (name, jump)
  # and the push segment starts where the descent ends
  assert np.abs(np.asarray(plan.seg[0]) - at(cfg.push_height)).max() < 0.1
