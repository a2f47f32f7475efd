"""The shared core of the VIMA-Bench tasks (spec §6), one namespace for the task modules.

Task modules write `from vimajax.tasks import base` and use `base.X`; the code lives in
cohesive modules that this one re-exports:

* `episode`  the pytree types every task shares (`Episode`, `Goals`, `PromptSpec`, `TaskState`,
  `Action`), the fixed slot counts, `TaskError`, `make_episode` and name -> index helpers;
* `tables`   per-object-type numpy tables (extents, size ranges, symmetry, footprint boxes) and
  the size draws;
* `stream`   `Stream`, the one-draw random stream of a sampler;
* `geometry` yaw quaternions, VIMA reference points, footprints;
* `rules`    the success rules (§6.1-6.4), `evaluate_generic` and the generic oracle (§6.5).
"""
from vimajax.tasks.episode import (  # noqa: F401
    MAX_GOALS, MAX_PLACEHOLDERS, NUM_FLAGS, NUM_PARAMS, NUM_WORDS, POSE, ROT_EPS, TASK_NAMES,
    WORKSPACE_HIGH, WORKSPACE_LOW, ZONE, Action, Episode, Goals, PromptSpec, TaskError, TaskState,
    clip_action, ids, init_state, make_episode, tex_ids)
from vimajax.tasks.geometry import (  # noqa: F401
    collision_radius, footprint_boxes, footprint_contains, footprint_point, initial_object_pose,
    quat_of_yaw, ref_xy, rot2, yaw_close, yaw_of_quat)
from vimajax.tasks.rules import (  # noqa: F401
    distractor_violation, evaluate_generic, goal_matches, object_ref, oracle_generic,
    outside_workspace, pending_out_of_workspace, place_action, testable, update_policy_a,
    update_policy_f)
from vimajax.tasks.stream import Stream, as_stream  # noqa: F401
from vimajax.tasks.tables import (  # noqa: F401
    BOXES, CONTAINER_RULE, DARK_OF, EXTENT, FOLLOWS_SAMPLE, HOLLOW, HULL_BOXES, LIGHT_OF, MOVABLE,
    ORIGIN, PROFILE, SIZE_HIGH, SIZE_LOW, SYMMETRY, geometry_size, sample_size)
