"""The names `python -m vimajax.gen` accepts (`vimajax.gen` re-exports all of this): backends,
sources and executors, task and partition names resolved against the registry, and `GenError`,
the error of bad generation arguments."""
from __future__ import annotations

import importlib

from vimajax.data import schema

BACKENDS = ("auto", "jax", "warp")
SOURCES = ("auto", "sim", "synthetic")
EXECUTORS = ("auto", "kinematic", "physics")


class GenError(ValueError):
  """Bad generation arguments."""


def valid_task_names() -> tuple[str, ...]:
  """Task names from the registry (`vimajax.tasks.ALL_TASKS`) when it exists, else spec §0.2."""
  try:
    tasks = importlib.import_module("vimajax.tasks")
    all_tasks = getattr(tasks, "ALL_TASKS")
  except (ImportError, AttributeError):
    return schema.TASK_NAMES
  names = [t if isinstance(t, str) else getattr(t, "name", str(t)) for t in all_tasks]
  return tuple(names)


def canonical_partition(name: str) -> str:
  """Spec partition name (vima-bench §5.2); the level names L1..L4 are accepted as aliases."""
  name = schema.PARTITION_ALIASES.get(name, name)
  if name not in schema.PARTITION_TASKS:
    valid = list(schema.PARTITIONS) + list(schema.PARTITION_ALIASES)
    raise GenError(f"unknown partition {name!r}; valid: {', '.join(valid)}")
  return name


def resolve_tasks(spec: str, partition: str) -> list[str]:
  """'all' -> the partition's tasks; 'a,b' -> validated names, in the given order."""
  partition = canonical_partition(partition)
  in_partition = schema.PARTITION_TASKS[partition]
  if spec == "all":
    return list(in_partition)
  names = [s.strip() for s in spec.split(",") if s.strip()]
  valid = valid_task_names()
  for n in names:
    if n not in valid:
      raise GenError(f"unknown task {n!r}; valid task names: {', '.join(valid)} (or 'all')")
    if n not in in_partition:
      raise GenError(f"task {n!r} is not in partition {partition!r}; its tasks: {', '.join(in_partition)}")
  if len(set(names)) != len(names) or not names:
    raise GenError(f"--tasks must list distinct task names, got {spec!r}")
  return names
