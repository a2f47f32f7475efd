"""`Stream`: all the randomness of one task sampling call, cut from ONE threefry draw."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vimajax.tasks.episode import TaskError


class Stream:
  """All the randomness of one sampling call, cut from ONE threefry draw of `n` uniforms.

  Shapes and offsets are static, so this is trace-time bookkeeping; a single draw compiles about
  ten times faster than one `jax.random` call per choice (CPU: 40 calls ~7 s, one call ~0.7 s).
  """

  def __init__(self, key, n: int = 4096):
    self.u = jax.random.uniform(key, (n,), jnp.float32, 1e-7, 1.0 - 1e-7)
    self.n, self.i = n, 0

  def uniform(self, shape=(), lo=0.0, hi=1.0) -> jnp.ndarray:
    size = int(np.prod(shape))
    if self.i + size > self.n:
      raise TaskError(f"random stream exhausted ({self.n} values); pass a larger n to Stream")
    x = self.u[self.i:self.i + size].reshape(shape)
    self.i += size
    return lo + (hi - lo) * x

  def randint(self, shape, lo, hi) -> jnp.ndarray:
    """Uniform integers in [lo, hi) (lo, hi may be traced)."""
    lo, hi = jnp.asarray(lo, jnp.int32), jnp.asarray(hi, jnp.int32)
    x = lo + jnp.floor(self.uniform(shape) * (hi - lo).astype(jnp.float32)).astype(jnp.int32)
    return jnp.clip(x, lo, jnp.maximum(hi - 1, lo))

  def gumbel(self, shape) -> jnp.ndarray:
    return -jnp.log(-jnp.log(self.uniform(shape)))

  def bernoulli(self, p) -> jnp.ndarray:
    return self.uniform() < p


def as_stream(rs, n: int = 512) -> Stream:
  """`rs` itself if it is a Stream, else a fresh Stream from the key `rs` (one threefry draw)."""
  return rs if isinstance(rs, Stream) else Stream(rs, n)
