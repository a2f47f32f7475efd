"""Wall time of the full evaluation protocol (issue 8): the oracle through L1..L4 and a VIMA agent of
a given size (randomly initialised: the time does not depend on the weights), physics executor.

    python -m benchmarks.eval --part oracle,agent --size 20M --episodes-per-task 200 \
        --num-envs 1024 --out eval-bench                                                # GPU
    python -m benchmarks.eval --part agent --tiny --levels L1 --tasks visual_manipulation \
        --episodes-per-task 2 --num-envs 2 --backend warp                              # CPU smoke

Each part runs `eval.protocol.evaluate` (the same code as `python -m eval.protocol`) and records
its wall time (sampling, compile and rollouts included; per-level times in the JSON), the level
means and the tables under `--out/<part>`. The agent is a train.bc-style run directory written
here (config.json of `base.make_config("vima", size)` with a randomly initialised LM of the same
architecture, and params drawn N(0, 0.02) in the model's shapes), loaded by the protocol's own
`load_checkpoint`, so the path is the one a trained checkpoint takes. Rows go to
benchmarks/results.csv unless --no-record.

Where the time goes: every level logs and stores its breakdown (`eval.profile`: sampling, host
prompt assembly by part, rollout calls, loop ticks and slot steps, ms per tick, compiles with trace
and lowering); rows `level_wall_s/<policy>/<level>` carry it in their config. With --probe (agent
part, default tick) a tick's parts (start = world reset + prompt encoding, observe = render and
crops, act = policy step; physics: the executor step too) are then timed on one batch of num_envs,
each compiled alone: rows `tick_part_ms/<policy>/<part>`. The JSON and rows of the levels are
written before the probe runs.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

from vimajax.headless import default_gl

default_gl()  # before mujoco is imported: egl, osmesa or off

import jax

from benchmarks import results
from train.random_run import write_random_run

if not jax.config.jax_compilation_cache_dir:
  jax.config.update("jax_compilation_cache_dir",
                    os.path.join(os.path.dirname(os.path.dirname(__file__)), ".jax_cache"))

PARTS = ("oracle", "agent")


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="python -m benchmarks.eval", description=__doc__.split("\n")[0])
  p.add_argument("--part", default="oracle,agent", help="comma list of: " + ", ".join(PARTS))
  p.add_argument("--levels", default="L1..L4")
  p.add_argument("--tasks", default=None, help="comma list: only these tasks of each level")
  p.add_argument("--episodes-per-task", type=int, default=200)
  p.add_argument("--num-envs", type=int, default=1024)
  p.add_argument("--size", default="20M", help="agent size (train.configs.base sizes)")
  p.add_argument("--tiny", action="store_true", help="a tiny agent (CPU smoke)")
  p.add_argument("--executor", default="physics", choices=("kinematic", "physics"))
  p.add_argument("--backend", default="auto", choices=("auto", "jax", "warp"))
  p.add_argument("--queue", type=int, default=None,
                 help="oracle part: episodes per env slot per call (eval.protocol; default 4 "
                      "with physics)")
  p.add_argument("--agent-queue", type=int, default=None,
                 help="agent part: the same (default 1: the agent's prompt encoder would rerun "
                      "at every refill)")
  p.add_argument("--probe", default="tick", choices=("none", "tick", "physics"),
                 help="agent part, after the levels: time a tick's parts (start, prompt "
                      "encoding, observe, act; physics: the executor step too) on one batch, "
                      "each compiled alone (eval.profile.probe_tick; not in the protocol wall)")
  p.add_argument("--out", default=None, help="tables per part under OUT/<part>")
  p.add_argument("--json", default=None)
  p.add_argument("--no-record", dest="record", action="store_false")
  a = p.parse_args(argv)
  from eval import protocol
  parts = [x for x in a.part.split(",") if x]
  bad = [x for x in parts if x not in PARTS]
  if bad or not parts:
    print(f"error: unknown part(s) {bad}; valid: {', '.join(PARTS)}", file=sys.stderr)
    return 2
  tasks = a.tasks.split(",") if a.tasks else None
  out_root = a.out or tempfile.mkdtemp(prefix="vimajax-bench-eval-")
  report = dict(device=results.device_name(), versions=results.versions(), parts={})
  for part in parts:
    t0 = time.time()
    name = "oracle" if part == "oracle" else f"vima-{a.size}" + ("-tiny" if a.tiny else "")
    done = set()  # what of this part is recorded: "levels" (before the probe), "probe"

    def save(s, part=part, name=name, t0=t0, done=done):
      """Records what finished (called before the probe, so a run cut short keeps the levels)."""
      report["parts"][part] = _part_report(s, name, time.time() - t0, a)
      if a.record:
        _record(s, name, a, levels="levels" not in done, probe=s["meta"]["probe"] is not None)
      done.add("levels")
      if a.json:
        with open(a.json, "w") as f:
          json.dump(report, f, indent=1, default=str)

    kw = dict(episodes_per_task=a.episodes_per_task, num_envs=a.num_envs, executor=a.executor,
              tasks=tasks, backend=a.backend, out=os.path.join(out_root, part),
              queue=a.queue if part == "oracle" else a.agent_queue,
              probe=None if part == "oracle" or a.probe == "none" else a.probe,
              before_probe=save, log=lambda m: print(m, flush=True))
    if part == "oracle":
      s = protocol.evaluate(a.levels, "oracle", **kw)
    else:
      run, _ = write_random_run(os.path.join(out_root, "agent-run"), a.size, a.tiny)
      s = protocol.evaluate(a.levels, checkpoint=str(run), **kw)
    print(f"[eval {part}] {name}: {time.time() - t0:.1f} s wall (protocol "
          f"{s['meta']['wall_s']:.1f} s); means {s['means']}", flush=True)
    save(s)
  print(json.dumps(report, indent=1, default=str))
  return 0


def _part_report(s, name: str, wall: float, a) -> dict:
  lv = {k: dict(wall_s=v["wall_s"], sample_s=v["sample_s"], time=v["time"])
        for k, v in s["meta"]["levels"].items()}
  return dict(policy=name, wall_s=wall, protocol_wall_s=s["meta"]["wall_s"], means=s["means"],
              levels=lv, probe=s["meta"]["probe"], files=s.get("files"),
              episodes_per_task=a.episodes_per_task, num_envs=a.num_envs,
              queue=s["meta"]["queue"], start_lanes=s["meta"]["start_lanes"])


def _record(s, name: str, a, *, levels: bool, probe: bool):
  """results.csv rows: the protocol wall, per level its mean and wall (config: the level's time
  breakdown, `eval.profile`), and the probe's ms per tick part."""
  from vimajax.sim_source import resolve_impl
  cfg = dict(levels=a.levels, episodes_per_task=a.episodes_per_task, executor=a.executor,
             policy=name, tasks=a.tasks or "all", queue=s["meta"]["queue"],
             start_lanes=s["meta"]["start_lanes"])
  row = dict(backend=resolve_impl(a.backend) if a.executor == "physics" else "kinematic",
             num_envs=a.num_envs)
  if levels:
    results.append("eval", f"protocol_wall_s/{name}", s["meta"]["wall_s"], "s", config=cfg, **row)
    for level, mean in s["means"].items():
      results.append("eval", f"level_mean/{name}/{level}", mean, "%", config=cfg, **row)
      info = s["meta"]["levels"][level]
      results.append("eval", f"level_wall_s/{name}/{level}", info["wall_s"], "s",
                     config=dict(cfg, level=level, time=info["time"]), **row)
  if probe:
    p = s["meta"]["probe"]
    for k, v in p["parts"].items():
      results.append("eval", f"tick_part_ms/{name}/{k}", v["ms"], "ms",
                     config=dict(cfg, first_s=v["first_s"], batch=p["batch"], probe=a.probe),
                     **row)


if __name__ == "__main__":
  sys.exit(main())
