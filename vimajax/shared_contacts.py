"""MJX-Warp's shared Data leaves: the one contact buffer of all worlds, and the counters beside it.

A batched MJX-Warp `Data` keeps some leaves unbatched (`mujoco.mjx.warp.types.DATA_NON_VMAP`):
the contact buffer (`contact__*`, `nacon`), filled by each collision pass for all worlds and tagged
by `contact__worldid`, plus sizes and index tables. A per-env select (`World.select_batch`) must
not broadcast them, and must not keep the old buffer whole either: a world that starts a new
episode would then report its PREVIOUS state's contacts until the next physics step.

`merge` builds the buffer of a per-env select, `relabel` re-tags a buffer computed for other
batch positions (a refill's lanes); `unknown_shared_fields` lists shared leaves that are
neither contacts nor known sizes, which `World` refuses (a mujoco_warp upgrade that shares another
per-world array would otherwise be selected wrongly without a sound)."""
from __future__ import annotations

import dataclasses

import jax.numpy as jnp

# Shared leaves that are no per-world state: buffer sizes, index tables of the constant model
# structure, and the collision pass's own scratch counter (rewritten by every pass).
SIZES_AND_TABLES = frozenset({
    "nacon", "naconmax", "naccdmax", "ncollision", "njmax", "njmax_nnz", "njmax_pad", "nvmax",
    "nvmax_pad", "nworld", "cdof_tri_row", "cdof_tri_col"})


def shared_fields() -> frozenset[str]:
  """The unbatched Data leaves of this mujoco_warp version."""
  from mujoco.mjx.warp.types import DATA_NON_VMAP
  return frozenset(DATA_NON_VMAP)


def per_env_leaf(impl: str):
  """Predicate on a WorldState leaf's tree path: does it carry the env axis? On MJX-Warp the
  shared leaves (`shared_fields`) do not; on MJX-JAX every leaf does."""
  if impl != "warp":
    return lambda path: True
  shared = shared_fields()
  return lambda path: getattr(path[-1], "name", None) not in shared


def unknown_shared_fields(shared: frozenset[str] | None = None) -> list[str]:
  """Shared leaves neither a contact array nor one of SIZES_AND_TABLES (sorted)."""
  shared = shared_fields() if shared is None else shared
  known = lambda f: f.startswith("contact__") or f in SIZES_AND_TABLES
  return sorted(f for f in shared if not known(f))


def _contact_names(imp) -> list[str]:
  """The buffer's contact fields, each one row per entry (an error otherwise: a merge or relabel
  would keep it whole). The flex fields (elem, flex, vert) are empty without flexes: left out."""
  size = imp.contact__worldid.shape[0]
  names = [f.name for f in dataclasses.fields(imp)
           if f.name.startswith("contact__") and getattr(imp, f.name).size]
  odd = [n for n in names if getattr(imp, n).shape[:1] != (size,)]
  if odd:
    raise ValueError(f"contact fields without the buffer's {size} rows: {odd}")
  return names


def relabel(imp, world_of):
  """`imp`'s contact buffer with each entry of lane l tagged world_of[l] (int [R]; l is the
  entry's contact__worldid, i.e. its env's position in the batch that computed it); the entries of
  lanes with world_of[l] < 0 are dropped, the rest keep their order. For states computed as a
  batch of R lanes and put into other rows of a batch (`World.put_batch`)."""
  size = imp.contact__worldid.shape[0]
  wid = world_of[jnp.clip(imp.contact__worldid, 0, world_of.shape[0] - 1)]
  keep = (jnp.arange(size) < imp.nacon.reshape(-1)[0]) & (wid >= 0)
  idx = jnp.nonzero(keep, size=size, fill_value=0)[0]
  fields = {n: getattr(imp, n)[idx] for n in _contact_names(imp)}
  fields["contact__worldid"] = wid.astype(imp.contact__worldid.dtype)[idx]
  nacon = jnp.sum(keep).astype(imp.nacon.dtype).reshape(imp.nacon.shape)
  return dataclasses.replace(imp, nacon=nacon, **fields)


def merge(take, new, old, into):
  """MJX-Warp Data internals (`Data._impl`) of a batch: `into` (the per-env select of new and
  old), with the contact buffer holding old's contacts of the worlds where ~take, then new's of
  the worlds where take (by contact__worldid; each source keeps its order). take bool [B].

  Where both together exceed the buffer, the entries past its end (new's first) are dropped and
  `nacon` is the buffer size, as a collision pass that overflows leaves it. The next collision pass
  rewrites the buffer from scratch; until then only `World.contacts` reads it."""
  size = old.contact__worldid.shape[0]
  row = jnp.arange(size)

  def mine(imp, taken):  # live entries of the worlds with take == taken
    wid = jnp.clip(imp.contact__worldid, 0, take.shape[0] - 1)
    return (row < imp.nacon.reshape(-1)[0]) & (take[wid] == taken)

  keep = jnp.concatenate([mine(old, False), mine(new, True)])
  idx = jnp.nonzero(keep, size=size, fill_value=0)[0]
  fields = {n: jnp.concatenate([getattr(old, n), getattr(new, n)])[idx]
            for n in _contact_names(old)}
  nacon = jnp.minimum(jnp.sum(keep), size).astype(old.nacon.dtype).reshape(old.nacon.shape)
  return dataclasses.replace(into, nacon=nacon, **fields)
