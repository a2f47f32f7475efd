"""vimajax.headless.default_gl: MUJOCO_GL is kept when set, chosen by the GL libraries found when
unset or empty (egl, then osmesa, then disable), and printed for shell scripts."""
import os
import subprocess
import sys

import pytest

from vimajax import headless


@pytest.mark.parametrize("found,want", [({"EGL", "OSMesa"}, "egl"), ({"OSMesa"}, "osmesa"),
                                        (set(), "disable")])
@pytest.mark.parametrize("preset", [None, ""])
def test_choice_by_libraries(monkeypatch, found, want, preset):
  monkeypatch.setattr(headless.ctypes.util, "find_library", lambda n: n if n in found else None)
  if preset is None:
    monkeypatch.delenv("MUJOCO_GL", raising=False)
  else:
    monkeypatch.setenv("MUJOCO_GL", preset)
  assert headless.default_gl() == want == os.environ["MUJOCO_GL"]


def test_kept_when_set_and_printed_for_scripts(monkeypatch):
  monkeypatch.setenv("MUJOCO_GL", "osmesa")
  assert headless.default_gl() == "osmesa"
  out = subprocess.run([sys.executable, headless.__file__], capture_output=True, text=True,
                       env=dict(os.environ, MUJOCO_GL="glfw"), check=True).stdout
  assert out.strip() == "glfw"
