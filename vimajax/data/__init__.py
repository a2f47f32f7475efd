"""vimajax.data: the demonstration dataset (schema, writer, reader) and object-centric views.

Write with `python -m vimajax.gen`; read with `open_dataset(dir)`; inspect with
`python -m vimajax.data.inspect DIR`.
"""
from vimajax.data.objects import (object_view, object_view_jax, object_views, object_views_jax,
                                  resize_area)
from vimajax.data.reader import Dataset, GrainSource, decode_prompt, open_dataset, prompt_pieces
from vimajax.data.schema import (
    ACTION_BINS, ACTION_KEYS, PARTITIONS, PLACEHOLDER_NAMES, TASK_NAMES, TRAIN_TASKS, DataConfig,
    EpisodeRequest, EpisodeSource, SchemaError, discretize_actions, field_specs, undiscretize_bins)
from vimajax.data.store import DatasetError

__all__ = [
    "ACTION_BINS", "ACTION_KEYS", "PARTITIONS", "PLACEHOLDER_NAMES", "TASK_NAMES", "TRAIN_TASKS",
    "DataConfig", "Dataset", "DatasetError", "EpisodeRequest", "EpisodeSource", "GrainSource",
    "SchemaError", "decode_prompt", "discretize_actions", "field_specs", "object_view",
    "object_view_jax", "object_views", "object_views_jax", "open_dataset", "prompt_pieces",
    "resize_area", "undiscretize_bins",
]
