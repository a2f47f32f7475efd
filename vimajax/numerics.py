"""Matmul precision of the simulation side (geometry, IK, control, physics, task rules).

On NVIDIA GPUs XLA runs float32 matmuls in TF32 (10-bit mantissa) unless told otherwise. The
closed-form IK then misses its 0.1 mm / 1 mrad self-check (measured on an H200: 92% of pick-place
primitives failed at step 0 as unreachable), suction welds take a rounded relative pose, and a
success rule can flip at its threshold. `full_precision` traces a function under
`jax.default_matmul_precision("highest")`: its dot products carry `Precision.HIGHEST` in the
jaxpr, whatever the caller's setting. The policy does not use it (bfloat16 matmuls are unaffected
by the setting and TF32 is fine for learning).
"""
from __future__ import annotations

import functools

import jax


def full_precision(fn):
  """`fn`, traced with float32 matmuls at full precision (see the module docstring)."""
  @functools.wraps(fn)
  def wrapped(*args, **kwargs):
    with jax.default_matmul_precision("highest"):
      return fn(*args, **kwargs)
  return wrapped
