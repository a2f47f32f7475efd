"""Episode videos and the prompt drawing: the files decode with the expected frame count and size,
and the prompt picture follows vima-bench §8.5 (a).
Executor: kinematic (idealised, fast on CPU)."""
import imageio.v3 as iio
import numpy as np
import pytest

from vimajax import env as E
from vimajax import prompt_image as PI
from vimajax import video as V

TASK = "visual_manipulation"


@pytest.fixture(scope="module")
def env():
  e = E.make(TASK, task_kwargs=E.partition_kwargs("L1", TASK), executor="kinematic")
  V.reset_episode(e, TASK, "L1", 0)
  return e


def test_prompt_strip_follows_8_5(env):
  strip = PI.prompt_strip(env.prompt, env.prompt_assets)
  assert strip.dtype == np.uint8 and strip.shape[0] == 128
  pieces = [p for p in E.pr.prompt_pieces(env.prompt, env.prompt_assets)]
  n_img = sum(k == "image" for k, _ in pieces)
  assert n_img == 2
  # each placeholder is its front image scaled to 128 px high (256 wide), the text is white/black
  text_w = sum(PI.text_image(v, 128, margin=5 if i == 0 else 0).shape[1]
               for i, (k, v) in enumerate(pieces) if k == "text")
  assert strip.shape[1] == text_w + 256 * n_img
  first = pieces[0]
  assert first[0] == "text"
  w0 = PI.text_image(first[1], 128, margin=5).shape[1]
  np.testing.assert_array_equal(strip[:, w0:w0 + 256], np.moveaxis(
      env.prompt_assets[pieces[1][1]]["rgb"]["front"], 0, -1))
  text = strip[:, :w0]
  assert (text[:, :5] == 255).all() and (text.min(-1) < 100).any()  # margin, black ink


def test_prompt_panel_wraps_to_width(env):
  p = PI.prompt_panel(env.prompt, env.prompt_assets, width=200)
  q = PI.prompt_panel(env.prompt, env.prompt_assets, width=512)
  assert p.shape[1] == 200 and q.shape[1] == 512 and p.shape[0] > q.shape[0]


@pytest.mark.parametrize("suffix", [".mp4", ".gif"])
def test_video_decodes(tmp_path, suffix):
  out = tmp_path / f"ep{suffix}"
  r = V.record(TASK, "L1", 0, "oracle", str(out), executor="kinematic", scale=0.5)
  assert r["success"] and r["steps"] == 1 and r["frames"] == 1 + r["steps"]
  frames = iio.imread(out, index=None)
  h, w = r["height"], r["width"]
  assert w == 256  # (front | top) 512 px, scaled by 0.5
  if suffix == ".mp4":
    assert frames.shape[0] == r["frames"]
    assert frames.shape[1:3] == (-(-h // 16) * 16, -(-w // 16) * 16)
  else:
    assert frames.shape[:3] == (r["frames"], h, w)
  assert frames[0].std() > 10  # an actual picture


def test_video_errors(tmp_path):
  with pytest.raises(V.VideoError, match=r"\.mp4, \.gif"):
    V.write_video([np.zeros((16, 16, 3), np.uint8)], tmp_path / "x.avi")
  with pytest.raises(V.VideoError, match="oracle, random"):
    V.record(TASK, "L1", 0, "nonexistent_policy", str(tmp_path / "x.gif"),
             executor="kinematic")
