"""The PRNG implementations a run's dropout key may use (`config.prng_impl`); jax only, so that
benchmarks.model can use it without the training stack.

"threefry" (jax's default, threefry2x32) keeps runs bit-identical to those before the field
existed. "rbg" / "unsafe_rbg" draw the random bits with XLA's RngBitGenerator, far cheaper than
threefry's hash rounds on accelerators (t5x and big_vision use them for dropout). rbg derives keys
(split / fold_in) with threefry, so derived keys stay well defined; unsafe_rbg derives them with
RngBitGenerator too (no independence guarantee). The rbg streams are fixed for a given jax/XLA
version, backend and sharding, so resume stays exact, but may change across them (threefry's
do not).
"""
from __future__ import annotations

import jax

PRNG_IMPLS = {"threefry": "threefry2x32", "rbg": "rbg", "unsafe_rbg": "unsafe_rbg"}


def check_prng_impl(impl: str) -> str:
  """`impl` if it names a `PRNG_IMPLS` entry, else ValueError naming them (no jax call: safe
  before jax.distributed.initialize)."""
  if impl not in PRNG_IMPLS:
    raise ValueError(f"unknown PRNG implementation {impl!r} (config.prng_impl); valid: "
                     f"{sorted(PRNG_IMPLS)}")
  return impl


def prng_key(seed: int, impl: str = "threefry"):
  """jax.random.key(seed) of the named implementation (a `PRNG_IMPLS` key)."""
  return jax.random.key(seed, impl=PRNG_IMPLS[check_prng_impl(impl)])
