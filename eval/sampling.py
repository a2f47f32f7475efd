"""Episode keys and sampling of the evaluation protocol (`eval.protocol` re-exports this
module's names; the seed scheme is in its docstring): `eval_key`, and the episodes of a level
sampled with retries (`_sample_level`) by a sampler kept per level (`_level_sampler`)."""
from __future__ import annotations

import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

from eval import profile
from eval.levels import level_taskset
from vimajax import rollout as ro
from vimajax.tasks import episode_key

EVAL_SEED = 2023
MAX_ATTEMPTS = 10
ROLLOUT_STREAM = 1000  # the attempt index whose key drives the rollout (policy / oracle draws)


def eval_key(task: str, level: str, episode: int, attempt: int = 0, seed: int = EVAL_SEED):
  return jax.random.fold_in(episode_key(task, level, episode, seed), attempt)


def sample_level(level: str, tasks, variant, per_task: int, num_envs: int, seed: int) -> dict:
  """A level's episodes as `run_level` takes them, with the time and compiles it took (in the
  calling thread: `evaluate` samples the next levels on a worker while a level runs).
  -> dict(ts, notes, jobs, eps, keys, ok, attempt, work_s, compiles)."""
  t0, window = time.time(), profile.CompileWindow()
  ts, notes, sampler = _level_sampler(level, tuple(tasks) if tasks else None, variant)
  jobs, eps, keys, ok, attempt = _sample_level(ts, sampler, ts.names, per_task, num_envs, seed)
  return dict(ts=ts, notes=notes, jobs=jobs, eps=eps, keys=keys, ok=ok, attempt=attempt,
              work_s=time.time() - t0, compiles=window.summary())


def _sample_level(ts, sampler, names, per_task, num_envs, seed):
  """Episodes of every (task, e) with retries -> (episode pytree [N] on host, keys [N], ok [N])."""
  jobs = [(n, e) for n in names for e in range(per_task)]
  attempt = np.zeros(len(jobs), np.int32)
  ok = np.zeros(len(jobs), bool)
  eps = None
  for a in range(MAX_ATTEMPTS):
    todo = np.flatnonzero(~ok)
    if not len(todo):
      break
    for s in range(0, len(todo), num_envs):
      idx = todo[s:s + num_envs]
      pad = np.concatenate([idx, np.repeat(idx[-1:], num_envs - len(idx))])
      keys = _keys([jobs[i] for i in pad], ts.level, a, seed)
      tids = jnp.asarray([ts.task_id(jobs[i][0]) for i in pad], jnp.int32)
      out = jax.device_get(sampler(keys, tids))
      if eps is None:
        eps = jax.tree.map(lambda x: np.zeros((len(jobs),) + x.shape[1:], x.dtype), out)
      good = np.asarray(out.ok)[:len(idx)]
      put = idx[good]
      eps = jax.tree.map(lambda d, x: _set(d, put, x[:len(idx)][good]), eps, out)
      ok[put], attempt[put] = True, a
  keys = np.asarray(_keys(jobs, ts.level, ROLLOUT_STREAM, seed))
  return jobs, eps, keys, ok, attempt


def _keys(jobs, level, attempt, seed):
  """Raw keys uint32 [len(jobs), 2] of (task, episode) jobs (one vmapped fold_in per task)."""
  out = np.zeros((len(jobs), 2), np.uint32)
  for name in dict.fromkeys(j[0] for j in jobs):
    sel = np.asarray([j[0] == name for j in jobs])
    ep = jnp.asarray([j[1] for j in jobs if j[0] == name], jnp.int32)
    out[sel] = np.asarray(jax.vmap(lambda e: eval_key(name, level, e, attempt, seed))(ep))
  return jnp.asarray(out)


def _set(dst, idx, val):
  dst[idx] = val
  return dst


@functools.lru_cache(maxsize=32)
def _level_sampler(level: str, tasks: tuple[str, ...] | None, variant: str | None):
  """(TaskSet, variant notes, jitted sampler) of a level, kept so that repeated runs of a level
  (several checkpoints, tests) reuse the traced and compiled sampler."""
  ts, notes = level_taskset(level, tasks, variant)
  return ts, notes, ro.make_sampler(ts, chunk=ro.SAMPLER_CHUNK)  # one compile per task (retries vary)
