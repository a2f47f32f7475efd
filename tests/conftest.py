"""Shared test setup: CPU JAX, a persistent compilation cache, headless rendering."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import jax  # noqa: E402

# JAX_COMPILATION_CACHE_DIR (e.g. an empty folder, to time a cold cache as CI has) overrides .jax_cache.
_CACHE = os.environ.get("JAX_COMPILATION_CACHE_DIR") or os.path.join(
    os.path.dirname(os.path.dirname(__file__)), ".jax_cache")
jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # small programs recur across files (param init)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
