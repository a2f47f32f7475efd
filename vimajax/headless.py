"""The MUJOCO_GL default on headless machines; call `default_gl()` before mujoco is imported.

mujoco picks its classic OpenGL backend from MUJOCO_GL when it is imported, and with
MUJOCO_GL=egl on a machine without libEGL (the GPU host) `import mujoco` itself fails. MJX-Warp
rendering needs no OpenGL; only `vimajax.render.CpuRenderer` (mujoco.Renderer) does.
"""
from __future__ import annotations

import ctypes.util
import os


def default_gl() -> str:
  """Sets MUJOCO_GL, unless already set (an empty value counts as unset): "egl" where libEGL is found, else "osmesa" where libOSMesa
  is, else "disable" (no classic renderer). Returns the value in effect."""
  if not os.environ.get("MUJOCO_GL"):
    if ctypes.util.find_library("EGL"):
      os.environ["MUJOCO_GL"] = "egl"
    elif ctypes.util.find_library("OSMesa"):
      os.environ["MUJOCO_GL"] = "osmesa"
    else:
      os.environ["MUJOCO_GL"] = "disable"
  return os.environ["MUJOCO_GL"]


if __name__ == "__main__":  # for shell scripts: `export MUJOCO_GL=$(python3 vimajax/headless.py)`
  print(default_gl())
