"""vimajax.shared_contacts: the contact buffer of a per-env select, on hand-built buffers (no
physics).

A stand-in for MJX-Warp's `Data._impl`: a shared contact buffer (contact__* of the buffer's size,
tagged by contact__worldid, `nacon` live entries) and one batched per-world leaf."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vimajax import shared_contacts as SC

SIZE = 6


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class Impl:
  contact__worldid: jnp.ndarray  # int [SIZE]
  contact__dist: jnp.ndarray     # float [SIZE]
  contact__pos: jnp.ndarray      # float [SIZE, 3]
  contact__vert: jnp.ndarray     # int [0, 2]: a flex field, empty without flexes
  nacon: jnp.ndarray             # int [1]
  qM: jnp.ndarray                # float [B, 2]: a batched leaf


def buffer(entries, tag, batch=3):
  """entries: the live contacts' world ids in buffer order; each contact's dist is tag + its row."""
  n = len(entries)
  wid = np.zeros(SIZE, np.int32)
  wid[:n] = entries
  dist = np.full(SIZE, -1.0, np.float32)
  dist[:n] = tag + np.arange(n)
  pos = np.repeat(dist[:, None], 3, 1)
  return Impl(jnp.asarray(wid), jnp.asarray(dist), jnp.asarray(pos), jnp.zeros((0, 2), jnp.int32),
              jnp.asarray([n], jnp.int32),
              jnp.full((batch, 2), tag, jnp.float32))


def live(imp):
  n = int(imp.nacon[0])
  return list(np.asarray(imp.contact__worldid[:n])), list(np.asarray(imp.contact__dist[:n]))


def test_mixed_take_keeps_old_contacts_of_kept_worlds_and_new_of_taken_ones():
  old = buffer([0, 1, 2, 1], tag=10.0)  # dists 10, 11, 12, 13
  new = buffer([2, 0, 1], tag=20.0)     # dists 20, 21, 22
  into = buffer([], tag=99.0)
  take = jnp.asarray([False, True, False])  # world 1 starts a new episode
  out = jax.jit(SC.merge)(take, new, old, into)
  worlds, dists = live(out)
  assert worlds == [0, 2, 1]
  assert dists == [10.0, 12.0, 22.0]
  np.testing.assert_array_equal(out.contact__pos[:3, 0], dists)  # every contact field moves alike
  np.testing.assert_array_equal(out.qM, into.qM)  # batched leaves come from the per-env select


def test_take_all_and_take_none_give_one_source_whole():
  old, new, into = buffer([0, 1, 1], 10.0), buffer([2, 2], 20.0), buffer([], 0.0)
  assert live(SC.merge(jnp.ones(3, bool), new, old, into)) == live(new)
  assert live(SC.merge(jnp.zeros(3, bool), new, old, into)) == live(old)


def test_overflow_keeps_old_first_and_caps_the_count():
  old = buffer([0, 0, 0, 0], tag=10.0)
  new = buffer([1, 1, 1, 2], tag=20.0)
  out = SC.merge(jnp.asarray([False, True, True]), new, old, buffer([], 0.0))
  worlds, dists = live(out)
  assert len(worlds) == SIZE
  assert dists == [10.0, 11.0, 12.0, 13.0, 20.0, 21.0]


def test_a_contact_field_not_shaped_like_the_buffer_is_an_error():
  old, new = buffer([0], 10.0), buffer([1], 20.0)
  bad = dataclasses.replace(old, contact__vert=jnp.zeros((3, 2), jnp.int32))
  with pytest.raises(ValueError, match="contact__vert"):
    SC.merge(jnp.zeros(3, bool), new, bad, old)


def test_unknown_shared_fields():
  assert SC.unknown_shared_fields(frozenset({"contact__pos", "nacon", "nworld"})) == []
  assert SC.unknown_shared_fields(frozenset({"contact__pos", "qpos_shared"})) == ["qpos_shared"]


def test_this_mujoco_warp_shares_only_known_fields():
  pytest.importorskip("warp")
  assert SC.unknown_shared_fields() == []


def test_relabel_tags_each_lanes_contacts_with_its_slot_and_drops_unused_lanes():
  lanes = buffer([0, 1, 0, 2], tag=30.0)  # contacts of a batch of 3 lanes
  out = jax.jit(SC.relabel)(lanes, jnp.asarray([4, -1, 1]))  # lane 1 dropped
  assert live(out) == ([4, 4, 1], [30.0, 32.0, 33.0])
  np.testing.assert_array_equal(out.contact__pos[:3, 0], [30.0, 32.0, 33.0])
  np.testing.assert_array_equal(out.qM, lanes.qM)  # only the buffer changes


def test_relabelled_lanes_merge_into_their_slots():
  old = buffer([0, 1, 2, 3, 4], tag=10.0)
  lanes = buffer([1, 0, 1], tag=20.0)  # lane 0 -> slot 3, lane 1 -> slot 0
  take = jnp.zeros(5, bool).at[jnp.asarray([3, 0])].set(True)
  out = SC.merge(take, SC.relabel(lanes, jnp.asarray([3, 0])), old, buffer([], 0.0, batch=5))
  assert live(out) == ([1, 2, 4, 0, 3, 0], [11.0, 12.0, 14.0, 20.0, 21.0, 22.0])
