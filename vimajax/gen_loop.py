"""The generation loop of `vimajax.gen.generate`: the dataset's slot order (`_Plan`), how each
source call's requests are shared among the tasks (`_allocate`), the loop that calls the source,
keeps each task's first successes and hands whole shards to the writer (`_run`), and the run's
time profile (`_profile`)."""
from __future__ import annotations

import math
import sys
import time

from vimajax.data import schema, store
from vimajax.gen_commit import _Committer
from vimajax.gen_spec import GenError


class _Plan:
  """Slot order of the dataset: slot j = (tasks[j % n], success j // n)."""

  def __init__(self, tasks, per_task, shard_size):
    self.tasks, self.per_task, self.shard_size = tasks, per_task, shard_size
    self.total = len(tasks) * per_task
    self.num_shards = math.ceil(self.total / shard_size)

  def slot(self, j):
    return self.tasks[j % len(self.tasks)], j // len(self.tasks)

  def shard_slots(self, s):
    return range(s * self.shard_size, min((s + 1) * self.shard_size, self.total))


def _allocate(need, tried, succeeded, next_attempt, capacity, tasks, partition, seed):
  """Requests for this round: per task, enough consecutive attempts for its need at its success rate."""
  want = {}
  for t in tasks:
    if need[t]:
      p = (succeeded[t] + 9) / (tried[t] + 10)
      want[t] = math.ceil(need[t] / p) + 1
  total = sum(want.values())
  if total > capacity:
    want = {t: max(1, w * capacity // total) for t, w in want.items()}
    while sum(want.values()) > capacity:
      big = max(want, key=lambda t: (want[t], t))
      want[big] -= 1
  return [schema.EpisodeRequest(t, partition, next_attempt[t] + i, seed)
          for t in tasks if want.get(t) for i in range(want[t])]


def _run(root, manifest, plan, src, cfg, partition, seed, capacity, progress, log, max_seconds=None,
         writers=None, write_procs=0):
  from tqdm import tqdm
  tasks = plan.tasks
  last = manifest["shards"][-1]["state"] if manifest["shards"] else {}
  gen_k = {t: last.get(t, {}).get("kept", 0) for t in tasks}
  next_attempt = {t: last.get(t, {}).get("next_attempt", 0) for t in tasks}
  found = {t: {} for t in tasks}  # k -> packed episode (not yet committed)
  succ_attempt = {t: {} for t in tasks}
  tried = {t: 0 for t in tasks}
  succeeded = {t: 0 for t in tasks}
  s = len(manifest["shards"])
  committed = sum(x["num_episodes"] for x in manifest["shards"])
  t0, new_eps, failed_run = time.time(), 0, 0
  bar = tqdm(total=plan.total, initial=committed, unit="ep", disable=not progress,
             desc="vimajax.gen", dynamic_ncols=True, file=sys.stderr)

  committer = _Committer(root, manifest, cfg, writers, window=math.ceil(capacity / plan.shard_size),
                         procs=write_procs)
  gen_s, tried_run = 0.0, 0

  def postfix():
    parts = [f"{schema.TASK_NAMES.index(t) + 1:02d}:{gen_k[t]}" for t in tasks]
    return " ".join(parts) + f" failed:{failed_run}"

  try:
    while s < plan.num_shards:
      slots = plan.shard_slots(s)
      if all(plan.slot(j)[1] in found[plan.slot(j)[0]] for j in slots):
        refs = [found[t].pop(k) for t, k in map(plan.slot, slots)]
        kept = {t: 0 for t in tasks}
        for j in range(slots.stop):
          kept[plan.slot(j)[0]] += 1
        state = {}
        for t in tasks:
          prev = last.get(t, {"kept": 0, "next_attempt": 0})
          cursor = succ_attempt[t][kept[t] - 1] + 1 if kept[t] > prev["kept"] else prev["next_attempt"]
          state[t] = {"kept": kept[t], "next_attempt": cursor, "failed": cursor - kept[t]}
        last = state
        counts = {t: sum(1 for j in slots if plan.slot(j)[0] == t) for t in tasks}
        committer.submit(s, refs, counts, state)
        s += 1
        continue
      if max_seconds is not None and tried_run and time.time() - t0 > max_seconds:
        break  # every shard complete so far is committed (the branch above runs first)
      need, j = {t: 0 for t in tasks}, slots.start
      while j < plan.total:  # look ahead whole shards until the batch can be filled
        t, k = plan.slot(j)
        need[t] += k >= gen_k[t]
        j += 1
        if j % plan.shard_size == 0 and sum(need.values()) >= capacity:
          break
      for t in tasks:  # successes already found beyond the window are not needed again
        need[t] = max(0, min(need[t], plan.per_task - gen_k[t]))
      requests = _allocate(need, tried, succeeded, next_attempt, capacity, tasks, partition, seed)
      for t in tasks:
        if tried[t] > 50 * plan.per_task + 1000 and succeeded[t] * 20 < tried[t]:
          raise GenError(f"task {t}: only {succeeded[t]} successes in {tried[t]} attempts; giving up")
      t_gen = time.perf_counter()
      raw = src.generate(requests)
      gen_s += time.perf_counter() - t_gen
      tried_run += 1
      for b, req in enumerate(requests):
        t = req.task
        next_attempt[t] = req.attempt + 1
        tried[t] += 1
        ok = bool(raw["success"][b])
        succeeded[t] += ok
        failed_run += (not ok) and gen_k[t] < plan.per_task  # surplus attempts are not failures
        if ok and gen_k[t] < plan.per_task:
          found[t][gen_k[t]] = (raw, b, req, gen_k[t])  # packed by the committer
          succ_attempt[t][gen_k[t]] = req.attempt
          gen_k[t] += 1
          new_eps += 1
          bar.update(1)
      bar.set_postfix_str(postfix())
  finally:
    committer.close()
  bar.close()
  wall = time.time() - t0
  complete = s >= plan.num_shards
  manifest["complete"] = complete
  store.write_json_atomic(root / store.MANIFEST, manifest)
  size = sum(x["bytes"] for x in manifest["shards"])
  summary = {
      "out": str(root), "complete": complete, "source": src.name, "synthetic": src.synthetic,
      "partition": partition, "seed": seed, "tasks": tasks, "num_episodes": manifest["num_episodes"],
      "counts": manifest["counts"], "failed": manifest["failed"],
      "this_run": {"new_episodes": new_eps,
                   "committed_episodes": manifest["num_episodes"] - committed, "attempts": sum(tried.values()), "failed": failed_run,
                   "wall_s": round(wall, 3),
                   "episodes_per_s": round(new_eps / wall, 3) if wall > 0 else None,
                   "num_envs": src.num_envs, "capacity": capacity, "backend": src.backend,
                   "profile": _profile(src, gen_s, committer)},
      "num_shards": len(manifest["shards"]), "bytes": size,
      "bytes_per_episode": size // max(1, manifest["num_episodes"]),
  }
  store.write_json_atomic(root / store.SUMMARY, summary)
  log(f"vimajax.gen: {summary['num_episodes']} episodes ({sum(manifest['failed'].values())} failed "
      f"attempts discarded) in {root}, {size / 2**20:.1f} MiB; this run {new_eps} new episodes in "
      f"{wall:.1f} s ({summary['this_run']['episodes_per_s']} ep/s), source={src.name}"
      + (" (SYNTHETIC)" if src.synthetic else ""))
  return summary


def _profile(src, gen_s, committer) -> dict:
  """Seconds per phase of this run: source calls (and the source's own split when it keeps one),
  summed writer-thread time (pack + zarr; of which packing, and the time in store.write_shard,
  on the threads or in the write processes), and time the generator waited for the writers."""
  out = {"source_s": round(gen_s, 3), "write_busy_s": round(committer.busy_s, 3),
         "write_pack_s": round(committer.pack_s, 3), "write_store_s": round(committer.store_s, 3),
         "write_wait_s": round(committer.wait_s, 3), "writers": committer.workers,
         "write_procs": committer.procs}
  for k, v in getattr(src, "timings", {}).items():
    out[f"source_{k}" + ("" if k == "batches" else "_s")] = round(v, 3)
  return out
