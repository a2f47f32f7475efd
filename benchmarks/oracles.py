"""Oracle success and steps per episode for all 17 tasks, against the peer's figures (vima-bench §10),
with episode statistics (objects, shapes and textures sampled, step counts).

    python -m benchmarks.oracles --seeds 1000 --num-envs 4096 --out oracles.md      # GPU (physics)
    python -m benchmarks.oracles --seeds 4 --num-envs 4 --backend warp --tasks rotate  # CPU smoke

Mode of the peer's measurement (§10): data generation (oracle-only goals included, no bonus steps,
limit = oracle_max_steps after reset); the 13 training tasks with the train pools, the 4 held-out
tasks with L4's. Per task, episodes are attempts 0, 1, 2, ... of `episode_key(task, level, attempt,
ORACLE_SEED)` whose sampling succeeded (Episode.ok), until `--seeds` are found (sampling failures
are counted, "resampled"); each group's tasks run in mixed-task calls through ONE compiled rollout
with the chosen executor: `--num-envs` x `--queue` episodes through the `--num-envs` slots of the
episode queue (`vimajax.rollout_queue`, the physics default) or lockstep batches (`--queue 1`).
Writes a markdown table (--out), a JSON with every count (--json) and rows to
benchmarks/results.csv (--no-record to skip).
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import time

from vimajax.headless import default_gl

default_gl()  # before mujoco is imported: egl, osmesa or off

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import results

if not jax.config.jax_compilation_cache_dir:
  jax.config.update("jax_compilation_cache_dir",
                    os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache"))

ORACLE_SEED = 7
MAX_DRAWS = 4  # attempts drawn per wanted episode before giving up on a task's sampler
# vima-bench §10, last column: the peer's oracle (original code, 38-50 seeds per task).
# task -> (min steps, max steps, mean steps, success rate)
PEER = {
    "visual_manipulation": (1, 1, 1.0, 1.0), "scene_understanding": (1, 1, 1.0, 1.0),
    "rotate": (1, 1, 1.0, 1.0), "rearrange": (1, 3, 2.0, 1.0),
    "rearrange_then_restore": (2, 6, 4.0, 1.0), "novel_adj": (1, 1, 1.0, 1.0),
    "novel_noun": (1, 1, 1.0, 1.0), "novel_adj_and_noun": (1, 3, 1.04, 0.98),
    "twist": (1, 2, 1.6, 1.0), "follow_motion": (2, 2, 2.0, 1.0), "follow_order": (2, 2, 2.0, 1.0),
    "sweep_without_exceeding": (1, 8, 1.5, 0.88), "sweep_without_touching": (2, 9, 3.7, 1.0),
    "same_texture": (2, 2, 2.0, 1.0), "same_shape": (2, 3, 2.03, 1.0),
    "manipulate_old_neighbor": (2, 2, 2.0, 1.0), "pick_in_order_then_restore": (3, 4, 3.0, 1.0),
}
SUCCESS_TARGET, STEPS_TOL = 0.99, 0.25  # issue 4 acceptance


class OracleBenchError(ValueError):
  pass


def groups(tasks=None):
  """[(level, task names)]: training tasks at "train", held-out tasks at "L4" (paper order)."""
  from vimajax.data.schema import HELD_OUT_TASKS, TASK_NAMES
  names = list(TASK_NAMES) if not tasks else list(tasks)
  bad = [t for t in names if t not in TASK_NAMES]
  if bad:
    raise OracleBenchError(f"unknown tasks {bad}; valid: {', '.join(TASK_NAMES)}")
  tr = [t for t in TASK_NAMES if t in names and t not in HELD_OUT_TASKS]
  ho = [t for t in TASK_NAMES if t in names and t in HELD_OUT_TASKS]
  return [(lv, ts) for lv, ts in (("train", tr), ("L4", ho)) if ts]


def _sample(ts, sampler, level, names, seeds, num_envs):
  """Per task the first `seeds` attempts that sample -> (episodes [N] host, task names [N],
  attempts [N], resampled {task: count})."""
  from vimajax.sim_source import request_keys
  found = {t: [] for t in names}
  resampled = collections.Counter()
  parts, order = [], []
  next_attempt = {t: 0 for t in names}
  while any(len(found[t]) < seeds for t in names):
    jobs = []
    for t in names:
      need = seeds - len(found[t])
      if need > 0:
        if next_attempt[t] > MAX_DRAWS * seeds + 10:
          raise OracleBenchError(f"{t}: only {len(found[t])} of {next_attempt[t]} attempts sampled")
        jobs += [(t, next_attempt[t] + i) for i in range(need)]
        next_attempt[t] += need
    for s in range(0, len(jobs), num_envs):
      chunk = jobs[s:s + num_envs]
      pad = chunk + [chunk[-1]] * (num_envs - len(chunk))
      keys = jnp.asarray(request_keys([(t, a, ORACLE_SEED) for t, a in pad], level))
      tids = jnp.asarray([ts.task_id(t) for t, _ in pad], jnp.int32)
      eps = jax.tree.map(np.asarray, jax.device_get(sampler(keys, tids)))
      ok = np.asarray(eps.ok)[:len(chunk)]
      take = []
      for i, (t, a) in enumerate(chunk):
        if ok[i] and len(found[t]) < seeds:
          found[t].append(a)
          take.append(i)
          order.append((t, a))
        elif not ok[i]:
          resampled[t] += 1
      if take:
        parts.append(jax.tree.map(lambda y: y[np.asarray(take)], eps))
  eps = jax.tree.map(lambda *x: np.concatenate(x), *parts)
  return eps, [t for t, _ in order], np.asarray([a for _, a in order]), dict(resampled)


def run_group(level, names, *, seeds, num_envs, executor, world, log=print, queue=1,
              keep_missed: bool = False) -> dict:
  """queue > 1: calls of num_envs x queue episodes through the num_envs slots of
  `vimajax.rollout_queue` (same episodes as lockstep batches of num_envs). keep_missed: the
  result's "missed" holds the Records of every episode that did not succeed (numpy, leading axis
  = those episodes) with their task and attempt, to replay or inspect them."""
  from vimajax import rollout as R
  from vimajax.policy import oracle_policy
  from vimajax.sim_source import request_keys
  t0 = time.time()
  ts = R.TaskSet(names, level, bonus_steps=0, construction_limit=False)
  sampler = R.make_sampler(ts, chunk=R.SAMPLER_CHUNK)  # one compile per task, whatever the mix
  eps, tasks, attempts, resampled = _sample(ts, sampler, level, names, seeds, num_envs)
  t_sample = time.time() - t0
  log(f"  {level}: sampled {len(tasks)} episodes in {t_sample:.1f} s")
  all_keys = request_keys([(t, int(a), ORACLE_SEED) for t, a in zip(tasks, attempts)], level)
  ex = R.KinematicExecutor() if executor == "kinematic" else R.PhysicsExecutor(world)
  from vimajax.rollout_queue import make_runner
  roll = make_runner(ts, oracle_policy(ts), ex, num_envs=num_envs, queue=queue,
                     include_oracle_goals=True)
  n, cap = len(tasks), num_envs * queue
  succ, fail = np.zeros(n, bool), np.zeros(n, bool)
  steps, trunc = np.zeros(n, np.int32), np.zeros(n, bool)
  t_compile, t_run = None, 0.0
  missed_recs, missed_idx = [], []
  for s in range(0, n, cap):
    idx = np.arange(s, min(s + cap, n))
    pad = np.concatenate([idx, np.repeat(idx[-1:], cap - len(idx))])
    batch = jax.tree.map(lambda x: jnp.asarray(x[pad]), eps)
    keys = jax.vmap(lambda k: jax.random.fold_in(k, 0x5EED))(
        jnp.asarray(all_keys[pad]))
    t = time.time()
    if t_compile is None:
      log(f"  {level}: first batch (compile + run) from {time.strftime('%H:%M:%S')}")
    rec = jax.device_get(roll(batch, None, keys, len(idx)))
    dt = time.time() - t
    if t_compile is None:
      t_compile = dt
    else:
      t_run += dt
    m = len(idx)
    succ[idx] = np.asarray(rec.final_success)[:m] & ~np.asarray(rec.final_failure)[:m]
    fail[idx] = np.asarray(rec.final_failure)[:m]
    steps[idx] = np.asarray(rec.steps)[:m]
    trunc[idx] = np.asarray(rec.truncated)[:m]
    if keep_missed:
      bad = np.flatnonzero(~succ[idx])
      missed_recs.append(jax.tree.map(lambda x: np.asarray(x)[bad], rec))
      missed_idx.append(idx[bad])
    log(f"  {level}: batch {s // cap + 1}/{-(-n // cap)} in {dt:.1f} s")
  lay = eps.layout
  active = np.asarray(lay.active)
  out = {}
  tarr = np.asarray(tasks)
  for t in names:
    sel = tarr == t
    a = active[sel]
    types = np.asarray(lay.obj_type)[sel][a]
    tex = np.asarray(lay.texture)[sel][a]
    st, ok = steps[sel], succ[sel]
    out[t] = dict(level=level, episodes=int(sel.sum()), success=int(ok.sum()),
                  failure=int(fail[sel].sum()), truncated=int(trunc[sel].sum()),
                  resampled=int(resampled.get(t, 0)),
                  steps_mean=float(st.mean()), steps_min=int(st.min()), steps_max=int(st.max()),
                  steps_mean_success=float(st[ok].mean()) if ok.any() else None,
                  steps_hist={int(k): int(v) for k, v in zip(*np.unique(st, return_counts=True))},
                  objects_mean=float(a.sum(1).mean()), objects_min=int(a.sum(1).min()),
                  objects_max=int(a.sum(1).max()),
                  shapes=_hist(types), textures=_hist(tex),
                  # the episodes that did not succeed, to replay them elsewhere (first 100):
                  # attempt index of episode_key(task, level, attempt, ORACLE_SEED), steps, failed
                  missed=[[int(attempts[i]), int(steps[i]), bool(fail[i])]
                          for i in np.flatnonzero(sel & ~succ)[:100]])
  n_batches = -(-n // cap)
  info = dict(level=level, tasks=names, episodes=n, sample_s=t_sample, first_batch_s=t_compile,
              steady_s=t_run, batches=n_batches, wall_s=time.time() - t0,
              queue=queue, steady_episodes_per_s=(n - min(n, cap)) / t_run if t_run > 0 else None)
  res = dict(cells=out, info=info)
  if keep_missed:
    idx = np.concatenate(missed_idx)
    res["missed"] = dict(task=tarr[idx], attempt=attempts[idx], level=np.full(len(idx), level),
                         records=jax.tree.map(lambda *x: np.concatenate(x), *missed_recs))
  return res


def save_missed(path, groups_missed) -> int:
  """The missed episodes of every group -> one .npz (no pickle: strings as unicode arrays):
  task, level, attempt, and the Records fields flattened as rec/<field>[/<sub>]."""
  arrays = {}
  parts = [m for m in groups_missed if m is not None and len(m["attempt"])]
  if not parts:
    np.savez_compressed(path, attempt=np.zeros(0, np.int64))
    return 0
  for k in ("task", "level", "attempt"):
    arrays[k] = np.concatenate([np.asarray(m[k]) for m in parts])
  recs = jax.tree.map(lambda *x: np.concatenate(x), *[m["records"] for m in parts])
  for kp, leaf in jax.tree_util.tree_flatten_with_path(recs)[0]:
    arrays["rec/" + "/".join(str(getattr(k, "name", getattr(k, "key", k))) for k in kp)] = leaf
  np.savez_compressed(path, **arrays)
  return len(arrays["attempt"])


def _hist(ids) -> dict:
  u, c = np.unique(np.asarray(ids), return_counts=True)
  return {int(k): int(v) for k, v in zip(u, c)}


def _names(hist: dict, table) -> str:
  """'n distinct: top-3 name (share)' of an id histogram."""
  tot = sum(hist.values()) or 1
  top = sorted(hist.items(), key=lambda kv: -kv[1])[:3]
  name = lambda i: getattr(table[i], "name", str(i)) if 0 <= i < len(table) else str(i)
  return f"{len(hist)}: " + ", ".join(f"{name(k)} {100 * v / tot:.0f}%" for k, v in top)


def markdown(cells: dict, meta: dict) -> str:
  """The per-task table (paper order) with the peer's figures and the acceptance checks."""
  from vimajax.assets import encyclopedia as enc
  from vimajax.data.schema import TASK_NAMES
  lines = [f"Oracle per task ({meta['executor']} executor, {meta['backend']} backend, "
           f"{meta['device']}; data-generation mode; {meta['seeds']} sampled episodes per task, "
           f"seed {ORACLE_SEED}; peer = vima-bench §10, original code, 38-50 seeds).", "",
           "| # | task | level | success | peer success | steps mean (min-max) | peer steps | "
           "steps ok (±25%) | success ≥ 99% | failed / truncated / resampled | objects mean "
           "(min-max) | shapes sampled | textures sampled |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
  for t in TASK_NAMES:
    if t not in cells:
      continue
    c = cells[t]
    lo, hi, mean, ps = PEER[t]
    rate = c["success"] / max(1, c["episodes"])
    sm = c["steps_mean_success"] if c["steps_mean_success"] is not None else c["steps_mean"]
    steps_ok = abs(sm - mean) <= STEPS_TOL * mean
    peer_steps = f"{mean:g}" if lo == hi else f"{mean:g} ({lo}-{hi})"
    lines.append(
        f"| {TASK_NAMES.index(t) + 1:02d} | {t} | {c['level']} | {100 * rate:.1f}% "
        f"({c['success']}/{c['episodes']}) | {100 * ps:.0f}% | {sm:.2f} ({c['steps_min']}-"
        f"{c['steps_max']}) | {peer_steps} | {'yes' if steps_ok else 'NO'} | "
        f"{'yes' if rate >= SUCCESS_TARGET else 'NO'} | {c['failure']} / {c['truncated']} / "
        f"{c['resampled']} | {c['objects_mean']:.2f} ({c['objects_min']}-{c['objects_max']}) | "
        f"{_names(c['shapes'], enc.OBJECTS)} | {_names(c['textures'], enc.TEXTURES)} |")
  lines += ["", "Steps: mean over successful episodes (all episodes when none succeeded); the "
            "min-max range is over all episodes. Objects: active object slots of the scene "
            "(targets, containers and distractors). Shapes / textures: distinct values over all "
            "active slots, then the three most frequent with their share.", ""]
  for g in meta["groups"]:
    lines.append(f"- {g['level']}: {g['episodes']} episodes in {g['wall_s']:.1f} s (sampling "
                 f"{g['sample_s']:.1f} s, first batch incl. compile {g['first_batch_s']:.1f} s, "
                 f"{g['batches']} calls of {meta['num_envs']} envs x queue {g.get('queue', 1)})")
  return "\n".join(lines) + "\n"


def _write(a, cells, meta) -> str:
  md = markdown(cells, meta)
  if a.out:
    with open(a.out, "w") as f:
      f.write(md)
  if a.json:
    with open(a.json, "w") as f:
      json.dump(dict(meta=meta, cells=cells), f, indent=1)
  return md


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m benchmarks.oracles", description=__doc__.split("\n")[0])
  p.add_argument("--seeds", type=int, default=1000, help="sampled episodes per task")
  p.add_argument("--num-envs", type=int, default=4096)
  p.add_argument("--tasks", default=None, help="comma list (default: all 17)")
  p.add_argument("--executor", default="auto", choices=("auto", "kinematic", "physics"),
                 help="auto: physics on warp / a GPU, else kinematic")
  p.add_argument("--backend", default="auto", choices=("auto", "jax", "warp"))
  p.add_argument("--queue", type=int, default=None,
                 help="episodes per env slot per call (vimajax.rollout_queue; default: 4 with "
                      "physics, 1 = lockstep batches of --num-envs)")
  p.add_argument("--out", default=None, help="markdown table path")
  p.add_argument("--json", default=None)
  p.add_argument("--dump-missed", default=None, metavar="NPZ",
                 help="write the Records (per-step poses, actions, flags) of every episode that "
                      "did not succeed, with task, level and attempt, to this .npz")
  p.add_argument("--no-record", dest="record", action="store_false")
  a = p.parse_args(argv)
  from vimajax.sim_source import default_executor, resolve_impl
  try:
    gs = groups(a.tasks.split(",") if a.tasks else None)
    impl = resolve_impl(a.backend)
  except ValueError as e:
    print(f"error: {e}", file=sys.stderr)
    return 2
  if a.seeds < 1 or a.num_envs < 1 or (a.queue is not None and a.queue < 1):
    print("error: --seeds, --num-envs and --queue must be >= 1", file=sys.stderr)
    return 2
  executor = default_executor(a.backend) if a.executor == "auto" else a.executor
  from vimajax.rollout_queue import DEFAULT_QUEUE
  queue = a.queue if a.queue is not None else (DEFAULT_QUEUE if executor == "physics" else 1)
  world = None
  if executor == "physics":
    from vimajax.world import World, WorldConfig
    world = World(WorldConfig(impl=impl, num_envs=a.num_envs if impl == "warp" else 1))
  t0 = time.time()
  cells, infos, missed = {}, [], []
  for level, names in gs:
    print(f"{level}: {len(names)} tasks x {a.seeds} episodes", flush=True)
    r = run_group(level, names, seeds=a.seeds, num_envs=a.num_envs, executor=executor,
                  world=world, log=lambda m: print(m, flush=True), queue=queue,
                  keep_missed=bool(a.dump_missed))
    cells.update(r["cells"])
    if a.dump_missed:
      missed.append(r["missed"])
      print(f"missed episodes so far: {save_missed(a.dump_missed, missed)} -> {a.dump_missed}",
            flush=True)
    infos.append(r["info"])
    _write(a, cells, dict(executor=executor, backend=impl, device=results.device_name(),
                          seeds=a.seeds, num_envs=a.num_envs, groups=infos,
                          wall_s=time.time() - t0, partial=True))  # kept if the run is cut short
  meta = dict(executor=executor, backend=impl, device=results.device_name(), seeds=a.seeds,
              num_envs=a.num_envs, groups=infos, wall_s=time.time() - t0,
              versions=results.versions())
  print(_write(a, cells, meta))
  if a.record:
    cfg = dict(seeds=a.seeds, executor=executor, tasks=len(cells), queue=queue)
    for t, c in cells.items():
      results.append("oracles", f"success_rate/{t}", c["success"] / c["episodes"], "fraction",
                     backend=impl, num_envs=a.num_envs, config=cfg)
      sm = c["steps_mean_success"] if c["steps_mean_success"] is not None else c["steps_mean"]
      results.append("oracles", f"steps_mean/{t}", sm, "steps", backend=impl,
                     num_envs=a.num_envs, config=cfg)
    results.append("oracles", "wall_s", meta["wall_s"], "s", backend=impl, num_envs=a.num_envs,
                   config=cfg)
  print(f"wall {meta['wall_s']:.1f} s", flush=True)
  return 0


if __name__ == "__main__":
  sys.exit(main())
