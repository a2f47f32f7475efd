"""A copy of all-MiniLM-L6-v2 for hosts without its PyPI package (the GPU host):

    python -m models.lm_export [--dest cache/minilm] [--weights float16|float32|none]

writes config.json, tokenizer.json and (unless --weights none) model.safetensors to `dest`
(default `models.language.MINILM_COPY` = <repo>/cache/minilm, ignored by git), where
`models.language.minilm_path()` finds it when the package is missing. float16: 43 MiB; none:
0.44 MiB (enough for `lm.random_init` runs, which still need the tokenizer).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from models.language import MINILM_COPY, minilm_path


def export_minilm(dest: str | Path = MINILM_COPY, weights: str = "float16") -> dict[str, int]:
    """Copies all-MiniLM-L6-v2 (config.json, tokenizer.json and, unless weights="none",
    model.safetensors cast to `weights`) from the installed package to `dest`; returns file sizes.

    float16 halves the 91 MB file (weights rounded to 11-bit mantissas, below the bf16 compute's
    8 bits); the loader casts back to float32. Meant for carrying to a host without the package.
    """
    import shutil

    import numpy as np
    from safetensors.numpy import load_file, save_file

    choices = ("float32", "float16", "none")
    if weights not in choices:
        raise ValueError(f"unknown weights {weights!r}; choose from {list(choices)}")
    src, dest = minilm_path(), Path(dest)
    if src.resolve() == dest.resolve():
        raise ValueError(f"{dest} is the source folder itself")
    dest.mkdir(parents=True, exist_ok=True)
    for f in ("config.json", "tokenizer.json"):
        shutil.copyfile(src / f, dest / f)
    if weights != "none":
        tensors = load_file(str(src / "model.safetensors"))
        save_file({k: np.ascontiguousarray(v.astype(weights)) for k, v in tensors.items()},
                  str(dest / "model.safetensors"))
    elif (dest / "model.safetensors").exists():
        (dest / "model.safetensors").unlink()
    return {p.name: p.stat().st_size for p in sorted(dest.iterdir())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m models.lm_export",
                                 description="export all-MiniLM-L6-v2 for a host without its package")
    ap.add_argument("--dest", default=str(MINILM_COPY))
    ap.add_argument("--weights", default="float16", choices=["float32", "float16", "none"])
    a = ap.parse_args(argv)
    for name, size in export_minilm(a.dest, a.weights).items():
        print(f"{a.dest}/{name}: {size / 2**20:.2f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
