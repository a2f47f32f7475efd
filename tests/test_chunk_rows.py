"""ChunkRows (rows kept as the renderer's fetched chunks) reads as the one array they would make."""
import numpy as np
import pytest

from vimajax.per_episode import ChunkRows, PerEpisode, take_rows


@pytest.fixture
def rows():
  rng = np.random.default_rng(0)
  full = rng.integers(0, 255, (10, 2, 3), dtype=np.uint8)
  # chunk 0 holds rows 5..9 (and a padding row), chunk 1 rows 0..4 shuffled
  perm = np.asarray([3, 0, 4, 1, 2])
  c1 = full[:5][perm]
  c0 = np.concatenate([full[5:], full[9:]])
  chunk = np.asarray([1] * 5 + [0] * 5)
  local = np.concatenate([np.argsort(perm), np.arange(5)])
  return full, ChunkRows([c0, c1], chunk, local, (2, 3), np.uint8)


def test_reads_as_the_stacked_rows(rows):
  full, cr = rows
  assert cr.shape == full.shape and len(cr) == 10 and cr.dtype == np.uint8
  np.testing.assert_array_equal(np.asarray(cr), full)
  for i in (0, 4, 5, 9, -1):
    np.testing.assert_array_equal(cr[i], full[i])
  for idx in ([7, 2, 2, 9], [4, 5, 6], [], np.asarray([0, 1])):
    np.testing.assert_array_equal(cr[idx], full[np.asarray(idx, int)])
  np.testing.assert_array_equal(cr[2:8:2], full[2:8:2])
  out = np.zeros((3, 2, 3), np.uint8)
  take_rows(cr, [6, 1, 8], out)
  np.testing.assert_array_equal(out, full[[6, 1, 8]])
  take_rows(full, [6, 1, 8], out)  # a plain array takes the same way
  np.testing.assert_array_equal(out, full[[6, 1, 8]])


def test_per_episode_pads_chunk_rows_like_an_array(rows):
  full, cr = rows
  index = [[0, 1, 2], [], [5, 6, 7, 8, 9], [3]]
  a, b = PerEpisode(full, index, (5, 2, 3), 7), PerEpisode(cr, index, (5, 2, 3), 7)
  np.testing.assert_array_equal(np.asarray(b), np.asarray(a))
  assert (np.asarray(b)[1] == 7).all() and (np.asarray(b)[0, 3:] == 7).all()


def test_bad_input_is_named(rows):
  full, cr = rows
  with pytest.raises(IndexError, match="out of range for 10 rows"):
    cr[10]
  with pytest.raises(IndexError, match="out of range"):
    cr[[0, 12]]
  with pytest.raises(ValueError, match="outside its chunk"):
    ChunkRows([full[:2]], [0, 0], [0, 2], (2, 3), np.uint8)
  with pytest.raises(ValueError, match=r"chunk numbers must lie in \[0, 1\)"):
    ChunkRows([full[:2]], [0, 1], [0, 1], (2, 3), np.uint8)
  with pytest.raises(ValueError, match="!= rows of"):
    ChunkRows([full[:2].astype(np.int16)], [0], [0], (2, 3), np.uint8)
