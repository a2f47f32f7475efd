"""Keeps a mujoco.Renderer's OpenGL objects safe from other renderers being closed or collected.

mujoco 3.17's `Renderer.close()` (also run by `__del__`) frees its MjrContext in whatever GL
context the thread has current before destroying its own context, and its EGL `GLContext.free`
ends with eglReleaseThread. So closing, or garbage-collecting, renderer B while renderer A's
context is current deletes A's textures and framebuffers (GL object names are per context: both
have the same ones), and a collection between A's make_current and its readPixels leaves A's image
unread (what np.empty held: a CI flake, mujoco's segmentation lookup 'index out of bounds').

The rule kept here: a renderer's context is current only inside `rendering(r)`, where no cyclic
collection runs, and a renderer is closed with its own context current (`close(r)`). A renderer
freed anywhere else then frees its objects with no context current, which touches nothing.
"""
from __future__ import annotations

import contextlib
import gc

import mujoco


@contextlib.contextmanager
def _no_collection():
  was_enabled = gc.isenabled()
  gc.disable()
  try:
    yield
  finally:
    if was_enabled:
      gc.enable()


def _release_current(r: mujoco.Renderer) -> None:
  """Leaves the thread with no current GL context (of r's backend: egl, osmesa or glfw)."""
  gl = r._gl_context  # mujoco's own attribute; None where MUJOCO_GL names no GL backend
  if gl is None:
    return
  backend = type(gl).__module__.rsplit(".", 1)[-1]
  if backend == "egl":
    import mujoco.egl as mj_egl
    from mujoco.egl import egl_ext as EGL
    EGL.eglMakeCurrent(mj_egl.EGL_DISPLAY, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE,
                       EGL.EGL_NO_CONTEXT)
  elif backend == "osmesa":
    from OpenGL import GL, osmesa
    osmesa.OSMesaMakeCurrent(None, None, GL.GL_FLOAT, 0, 0)
  elif backend == "glfw":
    import glfw
    glfw.make_context_current(None)
  else:
    raise RuntimeError(f"unknown mujoco GL backend {type(gl).__module__}; "
                       "known: mujoco.egl, mujoco.osmesa, mujoco.glfw")


def new_renderer(model: mujoco.MjModel, height: int, width: int) -> mujoco.Renderer:
  """mujoco.Renderer(model, height, width), its context not left current."""
  with _no_collection():
    r = mujoco.Renderer(model, height, width)
    _release_current(r)
  return r


@contextlib.contextmanager
def rendering(r: mujoco.Renderer):
  """Around r.render() calls (each makes r's context current): no collection inside, and r's
  context released on the way out."""
  with _no_collection():
    try:
      yield r
    finally:
      _release_current(r)


def close(r: mujoco.Renderer) -> None:
  """r.close() with r's own context current, so its MjrContext frees r's objects only."""
  with _no_collection():
    if r._gl_context is not None:
      r._gl_context.make_current()
    r.close()  # its GLContext.free un-currents the context before destroying it
