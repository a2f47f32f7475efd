"""Episode videos: the front and top views side by side under the multimodal prompt.

  python -m vimajax.video --task visual_manipulation --level L1 --seed 0 \
      [--policy oracle|random|CKPT_DIR] [--out episode.mp4|episode.gif] [--executor auto] \
      [--scale 1.0] [--fps 2]

One frame at reset and one after every env step (`vimajax.env`; physics primitives run inside one
compiled call, so intermediate physics frames are not available). The episode is episode `seed`
of (task, level), the key `vimajax.tasks.episode_key(task, level, seed)` that datasets and
evaluation use, so any of their episodes can be dumped. The step limit is VIMA's evaluation one
(`oracle_max_steps` + 2). `--policy CKPT_DIR` (a train.bc run directory) runs the agent in the
shared rollout (`vimajax.rollout`) and replays its actions through the env.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vimajax.headless import default_gl

default_gl()  # before mujoco is imported: egl, osmesa or off

import jax
import numpy as np
from PIL import Image, ImageDraw

from vimajax import env as E
from vimajax import prompt_image as PI
from vimajax.tasks import episode_key

FORMATS = (".mp4", ".gif")
BONUS_STEPS = 2


class VideoError(E.EnvError):
  pass


def compose_frame(obs: dict, panel: np.ndarray, caption: str = "") -> np.ndarray:
  """uint8 [H, 512, 3]: `panel` (the prompt, 512 wide) over front | top, with a caption line."""
  views = np.concatenate([np.moveaxis(obs["rgb"][v], 0, -1) for v in E.VIEWS], axis=1)
  parts = [panel, views]
  if caption:
    parts.append(PI.text_image(caption, 22, 14, margin=6))
    parts[-1] = _fit_width(parts[-1], views.shape[1])
  return np.concatenate(parts, axis=0)


def _on_white(img: np.ndarray, h: int, w: int) -> np.ndarray:
  """`img` [h0, w0, 3] at the top left of a white [h, w, 3] canvas (cropped if larger)."""
  out = np.full((h, w, 3), 255, np.uint8)
  out[:min(h, img.shape[0]), :min(w, img.shape[1])] = img[:h, :w]
  return out


def _fit_width(img, w):
  return _on_white(img, img.shape[0], w)


def _pad16(frame: np.ndarray) -> np.ndarray:
  h, w = frame.shape[:2]
  return _on_white(frame, -(-h // 16) * 16, -(-w // 16) * 16)


def _scale(frame: np.ndarray, s: float) -> np.ndarray:
  if s == 1.0:
    return frame
  h, w = frame.shape[:2]
  return np.asarray(Image.fromarray(frame).resize((max(1, round(w * s)), max(1, round(h * s))),
                                                  Image.LANCZOS))


def reset_episode(env: E.Env, task: str, level: str, seed: int, attempts: int = 10):
  """Reset `env` to episode `seed` of (task, level); a failed sampling retries with
  fold_in(key, attempt) as the evaluation protocol does. -> (obs, key)."""
  key = episode_key(task, level, seed)
  for a in range(attempts):
    k = key if a == 0 else jax.random.fold_in(key, a)
    try:
      return env.reset(key=k), k
    except E.SamplingError:
      continue
  raise VideoError(f"episode {seed} of {task}/{level}: sampling failed {attempts} times")


def run_episode(env: E.Env, obs: dict, act, max_steps: int, scale: float = 1.0) -> dict:
  """Step `env` with `act(env, obs, t) -> action dict | None` (None stops) until done or
  `max_steps`. -> dict(frames [uint8 [H, W, 3]], steps, success, failure)."""
  panel = PI.prompt_panel(env.prompt, env.prompt_assets, width=2 * obs["rgb"]["top"].shape[-1])
  name = f"{env.task_name} ({env.executor} executor)"
  frames = [_scale(compose_frame(obs, panel, f"{name} | reset"), scale)]
  info, t = {"success": False, "failure": False}, 0
  for t in range(1, max_steps + 1):
    a = act(env, obs, t - 1)
    if a is None:
      t -= 1
      break
    obs, _, done, info = env.step(a)
    state = "SUCCESS" if info["success"] else "FAILURE" if info["failure"] else ""
    frames.append(_scale(compose_frame(obs, panel, f"{name} | step {t} {state}"), scale))
    if done:
      break
  return dict(frames=frames, steps=t, success=info["success"], failure=info["failure"])


def write_video(frames, path, fps: float = 2.0, last_hold: float = 1.5) -> Path:
  """mp4 (imageio-ffmpeg, H.264; frames padded to multiples of 16) or gif (pillow; the last frame
  shown `last_hold` s longer)."""
  import imageio.v2 as iio
  path = Path(path)
  if path.suffix not in FORMATS:
    raise VideoError(f"unsupported video format {path.suffix!r}; valid: {', '.join(FORMATS)}")
  path.parent.mkdir(parents=True, exist_ok=True)
  if path.suffix == ".mp4":
    with iio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1,
                        ffmpeg_log_level="error") as w:
      for f in frames:
        w.append_data(_pad16(f))
  else:
    dur = [1000.0 / fps] * len(frames)
    dur[-1] += 1000.0 * last_hold
    pil = [Image.fromarray(f).quantize(colors=128, method=Image.Quantize.MEDIANCUT)
           for f in frames]
    pil[0].save(path, save_all=True, append_images=pil[1:], duration=dur, loop=0,
                optimize=True)
  return path


def oracle_act(env, obs, t):
  return env.task.oracle(env).act(obs)


def random_act(seed: int = 0):
  rng = np.random.default_rng(seed)
  return lambda env, obs, t: {k: s.sample(rng) for k, s in env.action_space.items()}


def checkpoint_actions(ckpt: str, task: str, level: str, key, executor: str):
  """Run a trained agent on the episode `key` in the shared rollout; -> act replaying its actions.
  UNTESTED on this machine (no trained checkpoint in the repo)."""
  import jax.numpy as jnp
  from eval import protocol
  from vimajax import policy as pol, rollout as ro
  ag = protocol.load_checkpoint(ckpt)
  ts = ro.TaskSet([task], level)
  if executor == "physics":
    from vimajax.world import World, WorldConfig
    ex = ro.PhysicsExecutor(World(WorldConfig()))
  else:
    ex = ro.KinematicExecutor()
  observer, prompt_builder = protocol.agent_io(ag, ex, 1, None)
  keys = jnp.asarray(key)[None]
  eps = ro.make_sampler(ts)(keys, jnp.asarray([ts.task_id(task)], jnp.int32))
  policy = pol.model_policy(ag["model"], ag["params"], observer.like(), ts.max_steps)
  rec = jax.device_get(ro.make_rollout(ts, policy, ex, observer=observer)(
      eps, prompt_builder(eps, ts, keys), keys))
  steps = int(rec.steps[0])

  def act(env, obs, t):
    if t >= steps:
      return None
    return {k: np.asarray(getattr(rec.action, k)[0, t], np.float32) for k in E.ACTION_KEYS}

  return act


def record(task: str, level: str = "L1", seed: int = 0, policy: str = "oracle",
           out: str | None = None, executor: str = "auto", scale: float = 1.0,
           fps: float = 2.0, max_steps: int | None = None) -> dict:
  """Record one episode to `out` (default `<task>_<level>_<seed>.mp4`). -> summary dict."""
  task = E.resolve_task(task)
  env = E.make(task, task_kwargs=E.partition_kwargs(level, task), executor=executor)
  limit = env.task.oracle_max_steps + BONUS_STEPS if max_steps is None else int(max_steps)
  obs, key = reset_episode(env, task, E.partition_level(level), seed)
  if policy == "oracle":
    act = oracle_act
  elif policy == "random":
    act = random_act(seed)
  elif Path(policy).is_dir():
    act = checkpoint_actions(policy, task, E.partition_level(level), key, env.executor)
  else:
    raise VideoError(f"unknown policy {policy!r}; valid: oracle, random or a checkpoint directory")
  res = run_episode(env, obs, act, limit, scale)
  path = write_video(res["frames"], out or f"{task}_{level}_{seed}.mp4", fps)
  h, w = res["frames"][0].shape[:2]
  return dict(path=str(path), frames=len(res["frames"]), steps=res["steps"],
              success=res["success"], failure=res["failure"], height=h, width=w,
              executor=env.executor, prompt=env.prompt)


# One example episode (task, L1 seed) per paper category (vima-bench §0.2) for
# docs/videos/<category>.gif; follow_order seed 0 restacks back to its start, so seed 1.
CATEGORY_EPISODES = {"simple_object_manipulation": ("visual_manipulation", 0),
                     "visual_goal_reaching": ("rearrange", 0),
                     "novel_concept_grounding": ("novel_adj", 0),
                     "one_shot_video_imitation": ("follow_order", 1),
                     "visual_constraint_satisfaction": ("sweep_without_exceeding", 0),
                     "visual_reasoning": ("manipulate_old_neighbor", 0)}


def record_categories(out_dir="docs/videos", level="L1", executor="auto", scale=1.0,
                      fps=1.0) -> list[dict]:
  """`<out_dir>/<category>.gif` for every category of CATEGORY_EPISODES (the README's examples):
  python -c "from vimajax import video; video.record_categories(executor='kinematic')"."""
  return [record(t, level, s, "oracle", str(Path(out_dir) / f"{c}.gif"), executor, scale, fps)
          for c, (t, s) in CATEGORY_EPISODES.items()]


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m vimajax.video", description=__doc__.split("\n")[0])
  p.add_argument("--task", required=True, help="a task name (vimajax.tasks.ALL_TASKS)")
  p.add_argument("--level", default="L1", help="train, L1..L4 or a VIMA partition name")
  p.add_argument("--seed", type=int, default=0, help="episode index within (task, level)")
  p.add_argument("--policy", default="oracle", help="oracle | random | a checkpoint directory")
  p.add_argument("--out", default=None, help="output .mp4 or .gif")
  p.add_argument("--executor", default="auto", choices=E.EXECUTORS)
  p.add_argument("--scale", type=float, default=1.0, help="resize factor of every frame")
  p.add_argument("--fps", type=float, default=2.0)
  a = p.parse_args(argv)
  try:
    r = record(a.task, a.level, a.seed, a.policy, a.out, a.executor, a.scale, a.fps)
  except E.EnvError as e:
    p.error(str(e))
  print(f"{r['path']}: {r['frames']} frames {r['width']}x{r['height']}, {r['steps']} steps, "
        f"success={r['success']} ({r['executor']} executor)")
  return 0


if __name__ == "__main__":
  sys.exit(main())
