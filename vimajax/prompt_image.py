"""Drawing a multimodal prompt (vima-bench §8.5 a) with PIL, for videos, datasets and evaluation.

* `prompt_strip(prompt, assets)`: exactly the display wrapper's picture: the prompt split at
  its `{placeholder}`s, each text piece a white image 128 px high with black text (5 px left margin
  on the first piece), each placeholder its asset's front RGB scaled to 128 px high, all
  concatenated left to right. uint8 [128, W, 3].
* `prompt_panel(prompt, assets, width)`: the same pieces flowed into lines of a fixed width (words
  wrap, images inline), with object images cropped to their object so they stay legible when small.
  uint8 [H, width, 3]; H depends on the prompt.

`assets` is VIMA's `prompt_assets` dict (`{name: {"rgb": {"front": uint8 [3, H, W], ...},
"segm": {...}, "placeholder_type": ...}}`), as `vimajax.env.Env.prompt_assets` returns it.
"""
from __future__ import annotations

import functools

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from vimajax.tasks.prompts import prompt_pieces

WHITE, BLACK = (255, 255, 255), (0, 0, 0)
SCENE_ROWS = {"front": 32}  # front view: the table starts at row ~35.6 (vima-bench §2.2)
_FONTS = ("DejaVuSans.ttf", "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf")


@functools.lru_cache(maxsize=8)
def font(size: int) -> ImageFont.ImageFont:
  for f in _FONTS:
    try:
      return ImageFont.truetype(f, size)
    except OSError:
      continue
  return ImageFont.load_default(size)


def _hwc(chw) -> np.ndarray:
  return np.ascontiguousarray(np.moveaxis(np.asarray(chw, np.uint8), 0, -1))


def _resize_h(img: np.ndarray, h: int) -> np.ndarray:
  w = max(1, round(img.shape[1] * h / img.shape[0]))
  return np.asarray(Image.fromarray(img).resize((w, h), Image.LANCZOS))


def text_image(text: str, height: int = 128, size: int = 20, margin: int = 0) -> np.ndarray:
  """White uint8 [height, W, 3] with `text` in black, vertically centred."""
  f = font(size)
  w = int(np.ceil(f.getlength(text))) + margin
  im = Image.new("RGB", (max(w, 1), height), WHITE)
  ImageDraw.Draw(im).text((margin, height // 2), text, fill=BLACK, font=f, anchor="lm")
  return np.asarray(im)


def object_crop(asset: dict, view: str = "front", pad: int = 6) -> np.ndarray:
  """An asset's RGB [H, W, 3] cropped to a square around its objects (segm != 255); the whole
  image when nothing is segmented. Scene images lose only the background above the table."""
  rgb = _hwc(asset["rgb"][view])
  if asset.get("placeholder_type") == "scene":
    return rgb[SCENE_ROWS[view]:] if view in SCENE_ROWS else rgb  # the table, not the sky
  ys, xs = np.nonzero(np.asarray(asset["segm"][view]) != 255)
  if ys.size == 0:
    return rgb
  cy, cx = (ys.min() + ys.max()) / 2, (xs.min() + xs.max()) / 2
  half = max(ys.max() - ys.min(), xs.max() - xs.min()) / 2 + pad
  canvas = np.full((rgb.shape[0] + 4 * int(half) + 2, rgb.shape[1] + 4 * int(half) + 2, 3), 255,
                   np.uint8)
  o = 2 * int(half) + 1
  canvas[o:o + rgb.shape[0], o:o + rgb.shape[1]] = rgb
  y0, x0 = int(round(cy - half)) + o, int(round(cx - half)) + o
  s = int(round(2 * half))
  return canvas[y0:y0 + s, x0:x0 + s]


def prompt_strip(prompt: str, assets: dict, height: int = 128, size: int = 20) -> np.ndarray:
  """§8.5 (a): the prompt as ONE row, uint8 [height, W, 3]."""
  parts = []
  for i, (kind, val) in enumerate(prompt_pieces(prompt, assets)):
    if kind == "text":
      parts.append(text_image(val, height, size, margin=5 if i == 0 else 0))
    else:
      parts.append(_resize_h(_hwc(assets[val]["rgb"]["front"]), height))
  if not parts:
    return np.full((height, 1, 3), 255, np.uint8)
  return np.concatenate(parts, axis=1)


def prompt_panel(prompt: str, assets: dict, width: int, image_height: int = 48,
                 size: int = 16, margin: int = 6, crop_objects: bool = True) -> np.ndarray:
  """The prompt flowed into lines `width` px wide (text wraps at spaces; images inline, each
  `image_height` px high). uint8 [H, width, 3]."""
  f = font(size)
  tokens = []  # (kind, word or image, glued to the previous token)
  for kind, val in prompt_pieces(prompt, assets):
    if kind == "text":
      words = val.replace("\n", " ").split(" ")
      glue = bool(tokens) and not val[:1].isspace()  # "{base_obj}." keeps its full stop close
      tokens += [("text", w, glue and j == 0) for j, w in enumerate(words) if w]
    else:
      img = object_crop(assets[val]) if crop_objects else _hwc(assets[val]["rgb"]["front"])
      img = _resize_h(img, image_height)
      if img.shape[1] > width - 2 * margin:
        img = np.asarray(Image.fromarray(img).resize(
            (width - 2 * margin, max(1, image_height * (width - 2 * margin) // img.shape[1]))))
      tokens.append(("image", img, False))
  space = int(f.getlength(" "))
  lines, line, x = [], [], margin
  for kind, val, glue in tokens:
    w = int(np.ceil(f.getlength(val))) if kind == "text" else val.shape[1]
    if glue and line:
      x -= space - 1
    if line and x + w > width - margin:
      lines.append(line)
      line, x = [], margin
    line.append((kind, val, x))
    x += w + space
  if line:
    lines.append(line)
  line_h = image_height + 4
  im = Image.new("RGB", (width, max(1, len(lines)) * line_h + 2 * margin), WHITE)
  d = ImageDraw.Draw(im)
  for j, ln in enumerate(lines):
    y = margin + j * line_h
    for kind, val, x0 in ln:
      if kind == "text":
        d.text((x0, y + line_h // 2), val, fill=BLACK, font=f, anchor="lm")
      else:
        im.paste(Image.fromarray(val), (x0, y + (line_h - val.shape[0]) // 2))
  return np.asarray(im)
