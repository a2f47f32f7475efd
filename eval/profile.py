"""Where the protocol's wall time goes (issue 8): XLA compiles counted per thread and window, and
the per-level breakdown `run_level` stores in its info (`level_breakdown`).

The rollout is ONE fused program (policy, observation render, physics and task checks in a
`lax.while_loop`), so the host sees only its calls. Per level the breakdown has
* sample_s: episode sampling as the level waited for it (compiles included; with sampling ahead,
  `evaluate`'s default, only the part not hidden behind the previous level), and sample_work_s:
  the sampling itself, wherever it ran;
* prompt_s: host prompt assembly (tokenising, prompt-image render and crops, `build_prompts`);
* rollout_s: the rollout calls until their outcome is on the host (the existing sync point),
  compile included; run_s = rollout_s minus the trace, lowering and compiles inside the calls. The next call's
  prompts are built while the device runs, so run_s is the device time NOT hidden behind them:
  device time per call lies between its share of run_s and that plus prompt_s;
* ticks: rollout loop iterations (lockstep: the chunk's most steps; a tick is policy + render +
  physics for all num_envs slots), slot_steps = ticks x num_envs, agent_steps: steps of real
  episodes; tick_ms = run_s / ticks (see run_s);
* compiles: XLA compiles (count, seconds, persistent-cache hits, the biggest by function) and the
  seconds of tracing and lowering, of the level's own thread (runner, prompt renders, rollout;
  in_calls_secs: trace + lower + compile inside the rollout calls) and of its sampling.
"""
from __future__ import annotations

import collections
import threading
import time

from jax import monitoring

COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"  # jax._src.dispatch's names
TRACE_EVENT = "/jax/core/compile/jaxpr_trace_duration"
LOWER_EVENT = "/jax/core/compile/jaxpr_to_mlir_module_duration"
KINDS = {COMPILE_EVENT: "compile", TRACE_EVENT: "trace", LOWER_EVENT: "lower"}
CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
TOP_COMPILES = 6  # functions listed per window, by seconds

_log: list[tuple[int, float, float, str, str]] = []  # (thread id, start, end, kind, function)
_hits: list[tuple[int, float]] = []
_lock = threading.Lock()
_installed = False


def _on_span(event, start, end, **kw):
  if event in KINDS:
    with _lock:
      _log.append((threading.get_ident(), float(start), float(end), KINDS[event],
                   str(kw.get("fun_name", "?"))))


def _union_s(spans) -> float:
  """Seconds covered by [start, end] spans (a nested jit's trace lies inside its caller's)."""
  total, reach = 0.0, float("-inf")
  for a, b in sorted(spans):
    if b > reach:
      total += b - max(a, reach)
      reach = b
  return total


def _on_event(event, **kw):
  if event == CACHE_HIT_EVENT:
    with _lock:
      _hits.append((threading.get_ident(), time.time()))


def install():
  """Registers the compile listeners once per process (jax.monitoring has no scoping)."""
  global _installed
  with _lock:
    if not _installed:
      monitoring.register_event_time_span_listener(_on_span)
      monitoring.register_event_listener(_on_event)
      _installed = True


class CompileWindow:
  """Compiles of ONE thread from construction until `summary()` (call it in that thread's
  window end; the thread is the constructing one)."""

  def __init__(self):
    install()
    self.thread, self.t0 = threading.get_ident(), time.time()

  def entries(self, t1=None):
    t1 = time.time() if t1 is None else t1
    with _lock:
      return [e for e in _log if e[0] == self.thread and self.t0 <= e[2] <= t1]

  def seconds(self) -> float:
    """Wall seconds spent tracing, lowering or compiling so far (overlaps counted once)."""
    return _union_s([(e[1], e[2]) for e in self.entries()])

  def summary(self) -> dict:
    """{count (XLA compiles), secs (their seconds), trace_s, lower_s (wall seconds, nested
    traces once), cache_hits (persistent cache), top: {function: [compiles, seconds]}}."""
    es, t1 = self.entries(), time.time()
    with _lock:
      hits = sum(1 for h in _hits if h[0] == self.thread and self.t0 <= h[1] <= t1)
    total = lambda kind: round(_union_s([(e[1], e[2]) for e in es if e[3] == kind]), 3)
    by = collections.defaultdict(lambda: [0, 0.0])
    for _, a, b, kind, fun in es:
      if kind == "compile":
        by[fun][0] += 1
        by[fun][1] += b - a
    top = sorted(by.items(), key=lambda kv: -kv[1][1])[:TOP_COMPILES]
    return dict(count=sum(1 for e in es if e[3] == "compile"), secs=total("compile"),
                trace_s=total("trace"), lower_s=total("lower"), cache_hits=hits,
                top={k: [n, round(v, 3)] for k, (n, v) in top})


def level_breakdown(*, sample_wait_s, sample_work_s, sample_compiles, prompt_s, rollout_s,
                    rollout_compiles, ticks, num_envs, agent_steps, episodes) -> dict:
  """The per-level timing dict (module docstring); ticks: per rollout call (None: unknown, the
  queued rollout does not report its loop count)."""
  run_s = max(rollout_s - rollout_compiles["in_calls_secs"], 0.0)
  known = None if any(t is None for t in ticks) else int(sum(ticks))
  return dict(sample_s=round(sample_wait_s, 3), sample_work_s=round(sample_work_s, 3),
              prompt_s=round(prompt_s, 3), rollout_s=round(rollout_s, 3), run_s=round(run_s, 3),
              calls=len(ticks), ticks=known, ticks_per_call=list(ticks),
              slot_steps=None if known is None else known * num_envs,
              agent_steps=int(agent_steps), episodes=int(episodes),
              tick_ms=None if not known else round(1e3 * run_s / known, 2),
              compiles=dict(rollout=rollout_compiles, sample=sample_compiles))


def format_breakdown(level: str, b: dict) -> str:
  """One log line of a level's breakdown."""
  c = b["compiles"]
  return (f"{level} time: sample {b['sample_s']:.1f} s (work {b['sample_work_s']:.1f}, "
          f"{c['sample']['count']} compiles {c['sample']['secs']:.1f} s) | prompts "
          f"{b['prompt_s']:.1f} s | rollout {b['rollout_s']:.1f} s ({c['rollout']['count']} "
          f"compiles {c['rollout']['secs']:.1f} s, trace {c['rollout']['trace_s']:.1f} s, lower "
          f"{c['rollout']['lower_s']:.1f} s; run {b['run_s']:.1f} s, {b['calls']} calls, "
          f"ticks {b['ticks']}, {b['tick_ms']} ms/tick, slot steps {b['slot_steps']}, agent "
          f"steps {b['agent_steps']})")


def probe_tick(taskset, policy, executor, observer, episodes, prompts, keys, *,
               include_oracle_goals: bool = False, physics: bool = False, reps: int = 3,
               start_lanes: int | None = None) -> dict:
  """Device time of a tick's parts on one batch [B] (B = the rollout's num_envs), each part its
  own jit of the rollout's per-env function under one vmap, as `rollout_queue` runs it: start
  (world reset + task state for all B slots, the policy carry for the `start_lanes` claiming
  lanes, default all B), init_carry (the carry alone on those lanes: an agent's prompt encoding),
  observe (the observer: render and object crops), act (the policy step on those images) and,
  with physics, the executor's step (a primitive; its compile is the rollout's largest). The
  act and observe parts get the lanes' carries tiled to B (their values do not change the time;
  a 20M agent's carry for 4096 prompts at once did not fit an H100's 78 GiB, 2026-12-17).
  -> {part: dict(first_s, ms)}: first call (compile) seconds, then ms per call."""
  import jax
  import jax.numpy as jnp
  from vimajax import rollout as R
  from vimajax.policy import Obs
  from vimajax.rollout_queue import lane_starts
  from benchmarks.timing import timed
  from vimajax.tasks.base import clip_action
  ex = R.prepared_executor(taskset, executor)
  n = episodes.task_id.shape[0]
  lanes = n if start_lanes is None else max(1, min(int(start_lanes), n))
  slots = jnp.arange(n, dtype=jnp.int32)
  res = {}

  def put(name, fn, *args):
    out, first, per = timed(jax.jit(fn), *args, reps=reps)
    res[name] = dict(first_s=round(first, 3), ms=round(1e3 * per, 3))
    return out

  start_world, init_carry = lane_starts(taskset, policy, ex, include_oracle_goals)
  head = lambda t: None if t is None else jax.tree.map(lambda x: x[:lanes], t)
  tile = jnp.arange(n) % lanes

  def start(ep, pr, sl):
    c = start_world(ep, pr, sl)
    pc = init_carry(head(ep), head(pr))
    return c.replace(pc=jax.tree.map(lambda x: x[tile], pc))

  c = put("start", start, episodes, prompts, slots)
  put("init_carry", init_carry, head(episodes), head(prompts))

  def observe(ep, cc):
    pos, quat = ex.poses(cc.es)
    return observer(ep, pos, quat, cc.es)

  images = put("observe", jax.vmap(observe), episodes, c) if policy.needs_images else None

  def act(ep, cc, im, key):
    pos, quat = ex.poses(cc.es)
    obs = Obs(pos, quat, cc.ts, ep.layout.ee, cc.steps, im)
    return policy.act(cc.pc, obs, R.step_key(key, cc.steps))

  _, a = put("act", jax.vmap(act), episodes, c, images, keys)
  if physics:
    busy = jnp.ones((n,), bool)
    put("physics", lambda es, ep, aa, ts: ex.execute(es, ep, aa, busy, ts,
                                                     taskset.constraint_check),
        c.es, episodes, jax.vmap(clip_action)(a), c.ts)
  return dict(batch=int(n), lanes=lanes, reps=reps, parts=res)


def format_probe(p: dict) -> str:
  return (f"tick parts on {p['batch']} envs ({p.get('lanes', p['batch'])} start lanes): " + ", ".join(
      f"{k} {v['ms']:.1f} ms (first {v['first_s']:.1f} s)" for k, v in p["parts"].items()))
