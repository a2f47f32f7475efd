"""Object-centric views: bounding boxes and 32x32 crops cut from a segmentation (policy spec §3.2-3.4).

Shared by the dataset writer (observations and prompt assets) and the policy side. Plain numpy, one
image at a time (`object_view`), with a loop helper over leading axes (`object_views`).

For one image (H, W) and an ordered list of object segmentation ids:
* an object is *visible* when at least 2 pixels carry its id;
* visible object: with inclusive pixel extremes x_min..x_max (columns), y_min..y_max (rows),
  bbox = [x_c, y_c, h, w] = [(x_min+x_max)//2, (y_min+y_max)//2, y_max-y_min, x_max-x_min] (ints;
  h and w are one less than the crop size), crop = rgb[y_min:y_max+1, x_min:x_max+1];
* the crop is zero-padded to a square (floor(d/2) before, the rest after, on the shorter side) and
  resized to 32x32 with OpenCV's INTER_AREA rule (`resize_area`);
* slots are compacted observation-style: visible objects first, in id-list order, then padding slots
  (bbox 0, crop 0, mask False, index -1). The prompt-style rule ("skip invisible objects, pad to the
  batch maximum") is the same data read up to the number of True mask entries.

Images are HWC uint8 (the VIMA code is CHW: transpose if needed). Normalisation of boxes (§3.4) and
crops (mean/std) belongs to the model and is not applied here.
"""
from __future__ import annotations

import functools

import numpy as np

CROP_SIZE = 32
_COEF_BITS = 11  # OpenCV INTER_RESIZE_COEF_BITS for 8-bit linear resizing
_COEF_SCALE = 1 << _COEF_BITS


@functools.lru_cache(maxsize=512)
def _area_down_weights(n_in: int, n_out: int) -> np.ndarray:
  """[n_out, n_in] float64: fraction of each source pixel inside each output cell, / cell width."""
  scale = n_in / n_out
  w = np.zeros((n_out, n_in), np.float64)
  for d in range(n_out):
    lo, hi = d * scale, min((d + 1) * scale, n_in)
    for s in range(int(np.floor(lo)), int(np.ceil(hi))):
      overlap = min(hi, s + 1) - max(lo, s)
      if overlap > 1e-9:
        w[d, s] = overlap / (hi - lo)
  return w


@functools.lru_cache(maxsize=512)
def _area_up_weights(n_in: int, n_out: int) -> np.ndarray:
  """[n_out, n_in] int64 fixed-point (x2048) weights of OpenCV's INTER_AREA when enlarging."""
  scale, inv = n_in / n_out, n_out / n_in
  w = np.zeros((n_out, n_in), np.int64)
  for d in range(n_out):
    s = int(np.floor(d * scale))
    f = (d + 1) - (s + 1) * inv
    f = 0.0 if f <= 0 else f - np.floor(f)
    if s >= n_in - 1:
      s, f = n_in - 1, 0.0
    a1 = int(np.rint(f * _COEF_SCALE))
    w[d, s] += _COEF_SCALE - a1
    if a1:
      w[d, s + 1] += a1
  return w


def resize_area(img: np.ndarray, size: int = CROP_SIZE) -> np.ndarray:
  """Resize a square HWC uint8 image [n, n, C] to [size, size, C] like cv2.INTER_AREA.

  Shrinking averages source pixels weighted by their overlap with each output cell (OpenCV's
  resizeArea, float accumulation, round half to even). Enlarging uses OpenCV's INTER_AREA
  coefficients (nearest with a linear blend at cell borders) in 11-bit fixed point. Not
  byte-verified against cv2 (not installed here); the shrinking path is exact up to float rounding.
  """
  n, m = img.shape[:2]
  if n != m:
    raise ValueError(f"resize_area expects a square image, got {img.shape}")
  if n == size:
    return img.copy()
  x = img.astype(np.float64).transpose(2, 0, 1)  # [C, n, n]
  if n > size:
    w = _area_down_weights(n, size)
    out = np.clip(np.rint(w @ x @ w.T), 0, 255)
  else:
    w = _area_up_weights(n, size).astype(np.float64)  # integer products stay exact in float64
    out = np.clip(np.floor((w @ x @ w.T + (1 << (2 * _COEF_BITS - 1))) / (1 << (2 * _COEF_BITS))), 0, 255)
  return out.astype(np.uint8).transpose(1, 2, 0)


def pad_to_square(crop: np.ndarray) -> np.ndarray:
  """Zero-pad the shorter of the two spatial axes of an HWC crop: floor(d/2) before, rest after."""
  h, w = crop.shape[:2]
  d = abs(h - w)
  before, after = d // 2, d - d // 2
  pad = [(before, after), (0, 0)] if h < w else [(0, 0), (before, after)]
  return np.pad(crop, pad + [(0, 0)] * (crop.ndim - 2))


def object_boxes(seg: np.ndarray, obj_ids: np.ndarray):
  """Pixel extremes of each id in `seg` [H, W].

  Returns (extent int32 [N, 4] = (x_min, x_max, y_min, y_max), visible bool [N]); ids < 0 are padding
  and never visible.
  """
  ids = np.asarray(obj_ids).reshape(-1).astype(np.int64)
  n, (h, w) = ids.shape[0], seg.shape
  lut = np.full(256, -1, np.int64)
  for i in range(n - 1, -1, -1):  # the first occurrence of a repeated id wins
    if 0 <= ids[i] < 256:
      lut[ids[i]] = i
  slot = lut[seg]
  ys, xs = np.nonzero(slot >= 0)
  sl = slot[ys, xs]
  count = np.bincount(sl, minlength=n)
  x_min, y_min = np.full(n, w), np.full(n, h)
  x_max, y_max = np.full(n, -1), np.full(n, -1)
  np.minimum.at(x_min, sl, xs)
  np.maximum.at(x_max, sl, xs)
  np.minimum.at(y_min, sl, ys)
  np.maximum.at(y_max, sl, ys)
  visible = count >= 2
  extent = np.stack([x_min, x_max, y_min, y_max], axis=1).astype(np.int32)
  return np.where(visible[:, None], extent, 0), visible


def object_view(rgb: np.ndarray, seg: np.ndarray, obj_ids: np.ndarray, num_slots: int | None = None,
                crop_size: int = CROP_SIZE) -> dict[str, np.ndarray]:
  """Object-centric view of one image.

  Args:
    rgb: uint8 [H, W, 3]. seg: uint8 [H, W]. obj_ids: int [N] segmentation ids in order (-1 = none).
    num_slots: output slots (default N); must be >= N.
  Returns: bbox int16 [num_slots, 4] ([x_c, y_c, h, w]), crop uint8 [num_slots, crop, crop, 3],
    mask bool [num_slots], index int8 [num_slots] (position in obj_ids of the object in each slot, -1
    for padding). Visible objects come first.
  """
  obj_ids = np.asarray(obj_ids).reshape(-1)
  n = obj_ids.shape[0]
  num_slots = n if num_slots is None else num_slots
  if num_slots < n:
    raise ValueError(f"num_slots={num_slots} < number of ids {n}")
  extent, visible = object_boxes(seg, obj_ids)
  out = {
      "bbox": np.zeros((num_slots, 4), np.int16),
      "crop": np.zeros((num_slots, crop_size, crop_size, rgb.shape[-1]), np.uint8),
      "mask": np.zeros((num_slots,), bool),
      "index": np.full((num_slots,), -1, np.int8),
  }
  for slot, i in enumerate(np.flatnonzero(visible)):
    x0, x1, y0, y1 = (int(v) for v in extent[i])
    out["bbox"][slot] = ((x0 + x1) // 2, (y0 + y1) // 2, y1 - y0, x1 - x0)
    out["crop"][slot] = resize_area(pad_to_square(rgb[y0:y1 + 1, x0:x1 + 1]), crop_size)
    out["mask"][slot] = True
    out["index"][slot] = i
  return out


def object_views(rgb: np.ndarray, seg: np.ndarray, obj_ids: np.ndarray, num_slots: int | None = None,
                 crop_size: int = CROP_SIZE) -> dict[str, np.ndarray]:
  """`object_view` over leading axes: rgb [..., H, W, 3], seg [..., H, W], the same obj_ids [N].

  Returns bbox [..., num_slots, 4], crop [..., num_slots, c, c, 3], mask / index [..., num_slots].
  """
  lead = seg.shape[:-2]
  flat_rgb = rgb.reshape((-1,) + rgb.shape[-3:])
  flat_seg = seg.reshape((-1,) + seg.shape[-2:])
  views = [object_view(r, s, obj_ids, num_slots, crop_size) for r, s in zip(flat_rgb, flat_seg)]
  if not views:
    n = len(np.asarray(obj_ids).reshape(-1)) if num_slots is None else num_slots
    views = [object_view(np.zeros((1, 1, 3), np.uint8), np.zeros((1, 1), np.uint8),
                         np.full((n,), -1), n, crop_size)]
    return {k: np.zeros(lead + v.shape, v.dtype) for k, v in views[0].items()}
  return {k: np.stack([v[k] for v in views]).reshape(lead + views[0][k].shape) for k in views[0]}
