"""VIMA action discretisation, normalisation and the behaviour-cloning loss (spec §7).

An action is 12 scalars in a fixed order (the sorted action keys, then components):

  index  0-1   pose0_position x, y   bins 50, 100
  index  2-5   pose0_rotation q0..q3 (x, y, z, w)  bins 50 each
  index  6-7   pose1_position x, y   bins 50, 100
  index  8-11  pose1_rotation q0..q3 bins 50 each

Three representations:
* env action: dict `{pose0_position [...,2], pose0_rotation [...,4], pose1_position [...,2],
  pose1_rotation [...,4]}` float32 in metres / quaternion components;
* normalised `u` float32 [..., 12] in [0, 1]: `u_pos = (p - low) / (high - low)`, `u_rot = (q + 1) / 2`;
* bins `k` int32 [..., 12].

Encoding follows the released code exactly: boundaries `linspace(0, 1, n)` and left-closed
bucketing (`searchsorted(..., side="left")`, i.e. `k = ceil(u (n - 1))`); decoding is `u = k / n`
(spacing 1/n, not 1/(n-1): the code's inconsistent grid, kept for checkpoint parity, §7.2/§15 #11).
Inputs are clipped to [0, 1] before bucketing so every label is in range.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

ACTION_KEYS = ("pose0_position", "pose0_rotation", "pose1_position", "pose1_rotation")
KEY_DIMS = {"pose0_position": 2, "pose0_rotation": 4, "pose1_position": 2, "pose1_rotation": 4}
N_BINS = (50, 100, 50, 50, 50, 50, 50, 100, 50, 50, 50, 50)
N_COMPONENTS = len(N_BINS)  # 12
HEAD_NAMES = tuple(f"{k}_{c}" for k in ACTION_KEYS
                   for c in (("x", "y") if k.endswith("position") else ("q0", "q1", "q2", "q3")))
# Slices of the 12-vector per action key.
KEY_SLICES = {"pose0_position": slice(0, 2), "pose0_rotation": slice(2, 6),
              "pose1_position": slice(6, 8), "pose1_rotation": slice(8, 12)}
# Equal weight for position and rotation terms; components equally weighted inside (§7.3, [I #9]).
LOSS_WEIGHTS = np.array([0.5, 0.5, 0.25, 0.25, 0.25, 0.25] * 2, np.float32)
POSITION_LOW = np.array([0.25, -0.5], np.float32)
POSITION_HIGH = np.array([0.75, 0.5], np.float32)


def boundaries(n: int) -> np.ndarray:
  """The bucket boundaries of the released code: float32 [n] = linspace(0, 1, n)."""
  return np.linspace(0.0, 1.0, n, dtype=np.float32)


def _check_last(x, name: str):
  if x.shape[-1] != N_COMPONENTS:
    raise ValueError(f"{name} must have a last axis of {N_COMPONENTS} components, got {x.shape}")


def discretize(u: jax.Array) -> jax.Array:
  """Normalised actions [..., 12] in [0, 1] -> bins int32 [..., 12] (k = first boundary >= u)."""
  _check_last(u, "u")
  u = jnp.clip(jnp.asarray(u, jnp.float32), 0.0, 1.0)
  cols = [jnp.searchsorted(jnp.asarray(boundaries(n)), u[..., i], side="left")
          for i, n in enumerate(N_BINS)]
  return jnp.stack(cols, axis=-1).astype(jnp.int32)


def undiscretize(k: jax.Array) -> jax.Array:
  """Bins int [..., 12] -> normalised actions float32 [..., 12] = k / n (released decoding)."""
  _check_last(k, "k")
  return jnp.asarray(k, jnp.float32) / jnp.asarray(N_BINS, jnp.float32)


def normalize(action: dict) -> jax.Array:
  """Env action dict -> u float32 [..., 12] (clipped to [0, 1])."""
  missing = [k for k in ACTION_KEYS if k not in action]
  if missing:
    raise ValueError(f"action dict lacks {missing}; expected keys {list(ACTION_KEYS)}")
  parts = []
  for key in ACTION_KEYS:
    x = jnp.asarray(action[key], jnp.float32)
    if x.shape[-1] != KEY_DIMS[key]:
      raise ValueError(f"{key} must have last axis {KEY_DIMS[key]}, got {x.shape}")
    if key.endswith("position"):
      parts.append((x - POSITION_LOW) / (POSITION_HIGH - POSITION_LOW))
    else:
      parts.append((x + 1.0) / 2.0)
  return jnp.clip(jnp.concatenate(parts, axis=-1), 0.0, 1.0)


def denormalize(u: jax.Array) -> dict:
  """u [..., 12] -> env action dict, clipped to the action space; quaternions not renormalised."""
  _check_last(u, "u")
  u = jnp.asarray(u, jnp.float32)
  out = {}
  for key in ACTION_KEYS:
    x = u[..., KEY_SLICES[key]]
    if key.endswith("position"):
      out[key] = jnp.clip(x * (POSITION_HIGH - POSITION_LOW) + POSITION_LOW, POSITION_LOW,
                          POSITION_HIGH)
    else:
      out[key] = jnp.clip(2.0 * x - 1.0, -1.0, 1.0)
  return out


def action_to_bins(action: dict) -> jax.Array:
  """Env action dict -> training labels int32 [..., 12]."""
  return discretize(normalize(action))


def bins_to_action(k: jax.Array) -> dict:
  """Predicted bins int [..., 12] -> env action dict (what the released demo sends)."""
  return denormalize(undiscretize(k))


def split_logits(logits: jax.Array) -> tuple[jax.Array, ...]:
  """Concatenated logits [..., 700] -> 12 arrays [..., n_i]."""
  offsets = np.cumsum((0,) + N_BINS)
  if logits.shape[-1] != offsets[-1]:
    raise ValueError(f"expected {offsets[-1]} concatenated logits, got {logits.shape}")
  return tuple(logits[..., a:b] for a, b in zip(offsets[:-1], offsets[1:]))


def action_loss(logits: tuple, bins: jax.Array, step_mask: jax.Array) -> tuple[jax.Array, dict]:
  """Weighted per-head cross-entropy (§7.3).

  Args:
    logits: 12 arrays [B, T, n_i] (any float dtype; computed in float32).
    bins: int [B, T, 12] expert labels.
    step_mask: bool [B, T], True on real (non-padded) steps.
  Returns:
    (loss, metrics): loss = sum_t,b valid L_bt / #valid steps with
    L_bt = sum over poses of 1/2 (CE_x + CE_y) + 1/4 sum_c CE_qc; metrics hold the per-head mean CE
    and bin accuracy (argmax == label) over valid steps.
  """
  if len(logits) != N_COMPONENTS:
    raise ValueError(f"expected {N_COMPONENTS} logit heads, got {len(logits)}")
  m = step_mask.astype(jnp.float32)
  n_valid = jnp.maximum(m.sum(), 1.0)
  total = jnp.zeros((), jnp.float32)
  metrics = {}
  for i, (lg, name) in enumerate(zip(logits, HEAD_NAMES)):
    lg = lg.astype(jnp.float32)
    logp = jax.nn.log_softmax(lg, axis=-1)
    # the label's log-probability by a one-hot select, not a gather (whose gradient would be a
    # scatter-add); exact, and safe for logp = -inf off the label
    label = jax.nn.one_hot(bins[..., i], lg.shape[-1], dtype=bool)
    ce = -jnp.sum(jnp.where(label, logp, 0.0), axis=-1)
    ce_mean = (ce * m).sum() / n_valid
    acc = ((jnp.argmax(lg, -1) == bins[..., i]) * m).sum() / n_valid
    total = total + LOSS_WEIGHTS[i] * ce_mean
    metrics[f"ce/{name}"] = ce_mean
    metrics[f"acc/{name}"] = acc
  metrics["acc/mean"] = sum(metrics[f"acc/{n}"] for n in HEAD_NAMES) / N_COMPONENTS
  metrics["loss"] = total
  return total, metrics
