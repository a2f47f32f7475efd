"""Dataset statistics and a PNG contact sheet: `python -m vimajax.data.inspect DIR [--episodes 4]`.

Prints per-task counts, failed attempts, steps, objects and storage, and writes `contact_sheet.png`
(into DIR unless --png is given): one row per episode (first episodes of distinct tasks) with the
prompt text, the prompt assets (front over top view) and the observation frames (front over top)
with the object boxes of the stored object-centric view, and the frame-0 object crops.
"""
from __future__ import annotations

import argparse
import json
import sys
import textwrap
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from vimajax.data import reader, schema

_SCALE = 2  # images are drawn at half size


def statistics(ds: reader.Dataset) -> dict:
  """Per-task and overall statistics of a dataset (small fields only)."""
  steps, n_obj, n_assets = ds.column("num_steps"), ds.column("n_objects"), ds.column("num_assets")
  task_ids = ds.column("task_id")
  failed = ds.manifest.get("failed", {})
  per_task = {}
  for t in ds.tasks:
    sel = task_ids == schema.TASK_NAMES.index(t)
    k = int(sel.sum())
    per_task[t] = {
        "episodes": k, "failed_attempts": failed.get(t, 0),
        "success_rate": round(k / (k + failed.get(t, 0)), 4) if k else None,
        "steps_mean": round(float(steps[sel].mean()), 3) if k else None,
        "steps_min": int(steps[sel].min()) if k else None, "steps_max": int(steps[sel].max()) if k else None,
        "objects_mean": round(float(n_obj[sel].mean()), 3) if k else None,
    }
  size = sum(s["bytes"] for s in ds.manifest["shards"])
  return {
      "dir": str(ds.root), "source": ds.manifest["identity"]["source"],
      "partition": ds.manifest["identity"]["partition"], "episodes": len(ds),
      "shards": len(ds.shards), "complete": ds.manifest["complete"],
      "steps_mean": round(float(steps.mean()), 3) if len(ds) else None,
      "assets_mean": round(float(n_assets.mean()), 3) if len(ds) else None,
      "bytes": size, "bytes_per_episode": size // max(1, len(ds)),
      "store_rgb": ds.cfg.store_rgb, "per_task": per_task,
  }


def _half(img: np.ndarray) -> np.ndarray:
  return np.asarray(Image.fromarray(img).resize((img.shape[1] // _SCALE, img.shape[0] // _SCALE),
                                                Image.BILINEAR))


def _views_tile(rgb2: np.ndarray) -> np.ndarray:
  """[2, H, W, 3] (front, top) -> half-size tile [H, W/2, 3] with front above top."""
  return np.concatenate([_half(rgb2[0]), _half(rgb2[1])], axis=0)


def _seg_colors(seg2: np.ndarray) -> np.ndarray:
  """Stand-in RGB from segmentation when RGB is not stored."""
  rng = np.random.default_rng(0)
  palette = rng.integers(0, 256, (256, 3)).astype(np.uint8)
  return palette[seg2]


def episode_row(ep: dict, width_limit: int = 2400) -> Image.Image:
  """One contact-sheet row for a trimmed episode dict."""
  frames = ep["rgb"] if "rgb" in ep else _seg_colors(ep["seg"])
  tiles = [_views_tile(a) for a in ep["asset_rgb"]]
  gap = np.full((tiles[0].shape[0] if tiles else 128, 6, 3), 255, np.uint8)
  obs = []
  for t in range(frames.shape[0]):
    img = Image.fromarray(_views_tile(frames[t]))
    draw = ImageDraw.Draw(img)
    for v in range(2):
      for box, ok in zip(ep["obj_bbox"][t, v], ep["obj_mask"][t, v]):
        if ok:
          xc, yc, h, w = (int(x) for x in box)
          y_off = v * frames.shape[2] // _SCALE
          draw.rectangle([(xc - w / 2) / _SCALE, y_off + (yc - h / 2) / _SCALE,
                          (xc + w / 2) / _SCALE, y_off + (yc + h / 2) / _SCALE], outline=(255, 0, 0))
    obs.append(np.asarray(img))
  crops = ep["obj_crop"][0].reshape((-1,) + ep["obj_crop"].shape[-3:])
  crops = crops[ep["obj_mask"][0].reshape(-1)]
  crop_col = np.zeros((gap.shape[0], 64, 3), np.uint8)
  for i, c in enumerate(crops[:8]):
    r, q = divmod(i, 2)
    crop_col[r * 32:(r + 1) * 32, q * 32:(q + 1) * 32] = c
  parts = sum(([t, gap] for t in tiles), []) + [gap * 0 + 200] + sum(([o, gap] for o in obs), [])
  strip = np.concatenate(parts + [crop_col], axis=1)[:, :width_limit]
  header = 34
  row = Image.new("RGB", (strip.shape[1], strip.shape[0] + header), "white")
  row.paste(Image.fromarray(strip), (0, header))
  text = f"{ep['task']} (attempt {int(ep['attempt'])}, {int(ep['num_steps'])} steps): {ep['prompt']}"
  ImageDraw.Draw(row).multiline_text((4, 2), "\n".join(textwrap.wrap(text, 150)[:2]), fill=(0, 0, 0))
  return row


def contact_sheet(ds: reader.Dataset, num_episodes: int = 4) -> Image.Image:
  """Rows for the first episode of up to `num_episodes` distinct tasks."""
  picks = [int(ds.task_index[t][0]) for t in ds.tasks if len(ds.task_index[t])][:num_episodes]
  rows = [episode_row(ds[i]) for i in picks]
  if not rows:
    raise reader.store.DatasetError(f"{ds.root} holds no episodes")
  sheet = Image.new("RGB", (max(r.width for r in rows), sum(r.height + 8 for r in rows)), "white")
  y = 0
  for r in rows:
    sheet.paste(r, (0, y))
    y += r.height + 8
  return sheet


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m vimajax.data.inspect", description=__doc__.split("\n")[0])
  p.add_argument("dir")
  p.add_argument("--episodes", type=int, default=4, help="rows in the contact sheet")
  p.add_argument("--png", default=None, help="contact sheet path (default DIR/contact_sheet.png)")
  p.add_argument("--verify", action="store_true", help="also recompute every shard checksum")
  a = p.parse_args(argv)
  try:
    ds = reader.open_dataset(a.dir, allow_incomplete=True)
  except reader.store.DatasetError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  stats = statistics(ds)
  print(json.dumps(stats, indent=1))
  if a.verify:
    ds.verify()
    print("checksums: ok")
  png = Path(a.png) if a.png else ds.root / "contact_sheet.png"
  contact_sheet(ds, a.episodes).save(png)
  print(f"contact sheet: {png}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
