"""HostBuffers hands a buffer out again only when no array still uses it."""
import numpy as np

from vimajax.host_buffers import HostBuffers


def test_reuses_a_free_buffer_and_never_one_in_use():
  pool = HostBuffers()
  a = pool.take((10, 4), np.uint8)
  b = pool.take((10, 4), np.uint8)
  assert pool.allocated == 2 and not np.shares_memory(a, b)  # a is in use
  a[:] = 7
  del a
  c = pool.take((8, 4), np.uint8)  # fits a's freed buffer (13 rows with the headroom)
  assert pool.allocated == 2 and c.shape == (8, 4) and (c == 7).all()
  d = c[2:]  # a derived view keeps the buffer busy after c is gone
  del c
  e = pool.take((8, 4), np.uint8)
  assert pool.allocated == 3 and not np.shares_memory(d, e) and not np.shares_memory(b, e)
  rows = [np.take(b, [0, 1], axis=0)]  # copies hold nothing
  del b, d, e
  f = pool.take((11, 4), np.uint8)
  assert pool.allocated == 3 and f.shape == (11, 4) and rows[0].shape == (2, 4)


def test_keys_on_dtype_and_row_shape_and_drops_a_free_one_when_none_fits():
  pool = HostBuffers(spare=2)
  x = pool.take((4, 3), np.uint8)
  del x
  y = pool.take((4, 3), np.int16)  # another dtype: its own buffer
  z = pool.take((4, 2), np.uint8)  # another row shape: its own buffer
  assert pool.allocated == 3
  del y, z
  big = [pool.take((100, 3), np.uint8) for _ in range(3)]  # none fits the 4-row spare
  assert len(pool._bufs[("|u1", (3,))]) == 4
  del big  # 4 unused: the next take that none fits drops the largest before allocating
  pool.take((200, 3), np.uint8)
  assert len(pool._bufs[("|u1", (3,))]) == 4 and pool.allocated == 7
