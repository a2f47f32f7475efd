"""Behaviour-cloning entry point: parses flags and calls `train_lib.train_and_evaluate`.

  python -m train.bc --config small [--workdir runs/vima_2m] [--config.field=value ...]
  python -m train.bc --config gato:20M --config.batch_size=64 --config.model.dropout=0.0

`--config NAME[:ARG]` names a file of train/configs (or a path to one); an unknown NAME or field is
an error naming the valid choices.
"""
from __future__ import annotations

import sys
from pathlib import Path

CONFIG_DIR = Path(__file__).parent / "configs"


def config_names() -> list[str]:
  return sorted(p.stem for p in CONFIG_DIR.glob("*.py") if p.stem not in ("__init__", "base"))


def resolve_config_arg(argv: list[str]) -> list[str]:
  """Rewrites `--config NAME[:ARG]` (or `--config=NAME[:ARG]`) to the config file's path."""
  out, i = [], 0
  while i < len(argv):
    a = argv[i]
    if a == "--config" and i + 1 < len(argv):
      out += ["--config", _path(argv[i + 1])]
      i += 2
      continue
    if a.startswith("--config="):
      a = "--config=" + _path(a.split("=", 1)[1])
    out.append(a)
    i += 1
  return out


def check_overrides(argv: list[str]) -> None:
  """Exits with a message naming the valid fields if a --config.<field> override is unknown."""
  import importlib.util
  from train.configs import base
  path = next((a.split("=", 1)[1] if "=" in a else argv[i + 1] for i, a in enumerate(argv)
               if a == "--config" or a.startswith("--config=")), None)
  fields = [a[len("--config."):].split("=", 1)[0] for a in argv if a.startswith("--config.")]
  if path is None or not fields:
    return
  file, _, arg = path.partition(":")
  spec = importlib.util.spec_from_file_location("_bc_config", file)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  cfg = mod.get_config(arg) if arg else mod.get_config()
  for f in fields:
    try:
      base.check_field(cfg, f)
    except ValueError as e:
      raise SystemExit(f"error: {e}") from None


def _path(value: str) -> str:
  name, sep, arg = value.partition(":")
  if name.endswith(".py"):
    return value
  if name not in config_names():
    raise SystemExit(f"error: unknown config {name!r}; valid: {', '.join(config_names())}")
  return str(CONFIG_DIR / f"{name}.py") + sep + arg


def main(argv=None) -> int:
  argv = resolve_config_arg(list(sys.argv if argv is None else argv))
  check_overrides(argv)
  from absl import app, flags
  from ml_collections import config_flags

  flags.DEFINE_string("workdir", None, "run directory (default runs/<config.name>)")
  config_flags.DEFINE_config_file("config", None, "train/configs file", lock_config=True,
                                  sys_argv=argv)  # overrides are read from argv

  def run(_):
    from train import train_lib
    cfg = flags.FLAGS.config
    if cfg is None:
      raise app.UsageError(f"--config is required; valid: {', '.join(config_names())}")
    workdir = flags.FLAGS.workdir or f"runs/{cfg.name}"
    summary = train_lib.train_and_evaluate(cfg, workdir)
    summary.pop("state", None)
    print(f"train: done at step {summary['step']}; final eval {summary['final_eval']}; "
          f"curves {summary['curves']}")

  app.run(run, argv=argv)
  return 0


if __name__ == "__main__":
  sys.exit(main())
