"""The Warp kernel cache for the GPU machine (sm_90: H100 and H200), built ahead of time on a CPU.

    .venv/bin/python scripts/warp_aot.py                     # -> cache/warp_kernels.tar.gz, ~8 min
    .venv/bin/python scripts/warp_aot.py --formats cubin     # CUBIN only (what driver 580 loads)

What it gives: cache/warp_kernels.tar.gz (~2 MiB), laid out like ~/.cache/warp:
`1.18.0/wp_<module>_<hash7>/` holding `<folder>.sm90.cubin`, `<folder>.sm90.ptx` and
`<folder>.meta`. benchmarks/gpu_suite.sh extracts it into ~/.cache/warp when it is carried
(`carry: ["cache/warp_kernels.tar.gz"]`), so that Warp finds the kernels of the first rollout
"(cached)" instead of compiling them (~130-150 s on a fresh machine, session 22).

How: Warp names a module's cache folder by a hash of its live kernels and of its options resolved
for one block_dim; the device is not part of it. This script runs small versions of the GPU
stages' programs on the CPU (MJX-Warp, 2 envs): oracle rollouts with the physics executor for a
suction pick-and-place task and for sweep_without_touching, then the generation source with the
Warp renderer. Each time they load a Warp module on the CPU, `CudaVariants` first works out the
block_dim the same load has on CUDA (the launch's block_dim, else 256) and compiles that variant
with NVRTC for sm_90 (at once: adding a kernel to a module changes its hash). Warp 1.18 loads CUBIN
when the driver's CUDA version is below its toolkit's (driver 580 = CUDA 13.0 < 13.4) and PTX
otherwise, so both are written. Where mujoco_warp branches on the device (`_TWINS`), the CUDA
side's kernel is built, or its block_dim used, here.

Checked against a GPU's own cache (session 25, 2026-12-17): of the 37 folders this script built,
35 have the same names (hashes) and the same CUBIN sizes as those the H100 compiled for the
oracles, gen and eval stages; the other 2 are the broadphase kernels, which mujoco_warp
specialises per world count (2 here, 4096 and 512 there), so a GPU compiles those for its own
num_envs. benchmarks/gpu_suite.sh seeds from the tracked benchmarks/warp_kernels_sm90.tar.gz (that
H100 cache) unless cache/warp_kernels.tar.gz is carried. Rebuild whenever Warp, mujoco-mjx, the
scene or these programs change: a changed kernel gets a new hash, and Warp then compiles it as
before.
"""
from __future__ import annotations

import argparse
import os
import sys
import tarfile
import tempfile
import threading
import time

os.environ.setdefault("MJX_WARP_ENABLED", "true")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

ARCH = 90  # H100 and H200
CUDA_LAUNCH_BLOCK_DIM = 256  # what Warp resolves an omitted or non-positive block_dim to on CUDA
OUT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "cache",
                   "warp_kernels.tar.gz")
PROGRAMS = ("oracles", "gen")
FORMATS = ("cubin", "ptx")
# (task, level) of the oracle rollouts: a suction pick-and-place task and a spatula task
ORACLE_TASKS = (("visual_manipulation", "train"), ("sweep_without_touching", "L4"))
GEN_REQUESTS = (("rotate", "train"), ("visual_manipulation", "train"))


class CudaVariants:
  """Compiles, for sm_90, the CUDA variant of every Warp module the CPU run loads.

  A CPU launch loads a module's block_dim=1 variant; CUDA would load the launch's block_dim (256
  when omitted), a variant with its own hash. The launch functions are wrapped to remember the
  block_dim they were asked for (the outermost call's: launch_tiled calls launch with the CPU's
  resolved 1), and `Module.load` to compile that variant into `cache_dir` (one folder per
  module variant, as Warp's own cache). `get_suggested_block_size`, which loads the module's
  default variant on CUDA only, is wrapped too."""

  def __init__(self, cache_dir: str, formats=("cubin",), log=print):
    self.cache_dir, self.formats, self.log = cache_dir, tuple(formats), log
    self.done = {}  # folder name -> (module name, block_dim, seconds)
    self.failed = {}  # folder name -> error
    self.guessed = set()  # folder names whose block_dim was not known from a launch
    self.cpu_only = set()  # ids of modules the CUDA run never loads (the CPU side of a twin)
    self._tls = threading.local()
    self._lock = threading.RLock()
    self._undo = []

  # ---------------------------------------------------------------------------- hooks
  def _stack(self):
    if not hasattr(self._tls, "stack"):
      self._tls.stack, self._tls.forced = [], []
    return self._tls.stack

  def requested(self, raw, fn, *args, **kwargs):
    """Runs fn with `raw` as the block_dim asked for, unless an outer call asked first."""
    st = self._stack()
    st.append(st[0] if st else raw)
    try:
      return fn(*args, **kwargs)
    finally:
      st.pop()

  def forced(self, block_dim: int, fn, *args, **kwargs):
    """Runs fn with every module it loads counted at `block_dim` on CUDA (a device branch)."""
    self._stack()
    self._tls.forced.append(block_dim)
    try:
      return fn(*args, **kwargs)
    finally:
      self._tls.forced.pop()

  def cuda_block_dim(self, module, block_dim):
    """-> (block_dim of the same load on CUDA, known)."""
    st = self._stack()
    if self._tls.forced:
      return self._tls.forced[-1], True
    if st:
      raw = st[-1]
      return (int(raw) if raw is not None and int(raw) > 0 else CUDA_LAUNCH_BLOCK_DIM), True
    # a direct Module.load: with no block_dim CUDA loads the module default, as here
    return module.options["block_dim"], block_dim is None

  def _patch(self, owner, name, new):
    self._undo.append((owner, name, getattr(owner, name)))
    setattr(owner, name, new)

  def install(self):
    import inspect

    import warp
    import warp._src.context as wpc
    import warp._src.jax.ffi as wpffi

    warp.init()
    for fname in ("launch", "launch_tiled"):
      orig = getattr(wpc, fname)
      sig = inspect.signature(orig)

      def wrapped(*args, _orig=orig, _sig=sig, **kwargs):
        # launch_tiled(*args, **kwargs) takes block_dim by keyword only
        raw = (kwargs["block_dim"] if "block_dim" in kwargs
               else _sig.bind(*args, **kwargs).arguments.get("block_dim"))
        return self.requested(raw, _orig, *args, **kwargs)

      self._patch(wpc, fname, wrapped)
      self._patch(warp, fname, wrapped)
    orig_ffi = wpffi._load_ffi_module
    self._patch(wpffi, "_load_ffi_module",
                lambda module, device, block_dim=None: self.requested(
                    block_dim, orig_ffi, module, device, block_dim))
    orig_load = wpc.Module.load

    def load(module, device, block_dim=None, *args, **kwargs):
      # the CUDA variant first, as on the GPU: a first build resolves deferred wp.static
      # expressions with that variant's options
      if wpc.runtime.get_device(device).is_cpu and id(module) not in self.cpu_only:
        self.compile(module, *self.cuda_block_dim(module, block_dim))
      return orig_load(module, device, block_dim, *args, **kwargs)

    self._patch(wpc.Module, "load", load)
    orig_suggest = wpc.get_suggested_block_size

    def suggest(kernel, device=None):
      # CUDA loads the module's default block_dim variant here (the launch may use another, as
      # collision_driver's nxn broadphase does); the CPU returns (1, 1) and loads nothing
      if (wpc.runtime.get_device(device).is_cpu and not kernel.is_generic
          and id(kernel.module) not in self.cpu_only):
        self.compile(kernel.module, kernel.module.options["block_dim"])
      return orig_suggest(kernel, device)

    self._patch(wpc, "get_suggested_block_size", suggest)
    self._patch(warp, "get_suggested_block_size", suggest)
    for owner, name, make in _TWINS:
      self._patch(owner(), name, make(self, getattr(owner(), name)))
    return self

  def uninstall(self):
    while self._undo:
      owner, name, orig = self._undo.pop()
      setattr(owner, name, orig)

  # ---------------------------------------------------------------------------- compile
  def compile(self, module, block_dim: int, known: bool = True):
    """The module's block_dim variant for sm_90 -> cache_dir/<Warp's folder name>/ (skipped when
    that folder is done)."""
    with self._lock:
      folder = module.get_module_identifier(block_dim)
      if folder in self.done or folder in self.failed:
        return
      t = time.time()
      module.get_module_hash(block_dim)
      options = module.resolved_options[block_dim]
      out = os.path.join(self.cache_dir, folder)
      try:
        for fmt in self.formats:
          module._compile(None, out, output_arch=ARCH, use_ptx=fmt == "ptx", options=options)
        # the names a CUDA load looks for (Module.load: same helpers, arch and suffix from the
        # device: 90 and none)
        want = [module._get_meta_name(block_dim)] + [
            module._get_compile_output_name(None, ARCH, use_ptx=f == "ptx", block_dim=block_dim)
            for f in self.formats]
        missing = [n for n in want if not os.path.exists(os.path.join(out, n))]
        if missing:
          raise FileNotFoundError(f"not written: {missing}")
      except Exception as e:  # noqa: BLE001 (reported, and the run goes on)
        self.failed[folder] = f"{type(e).__name__}: {e}"
        self.log(f"  FAILED {folder} (block_dim {block_dim}): {self.failed[folder][:200]}")
        return
      self.done[folder] = (module.name, block_dim, time.time() - t)
      if not known:
        self.guessed.add(folder)
      self.log(f"  sm_{ARCH} {folder} block_dim={block_dim} {time.time() - t:.1f} s")


def _jtdaj_twin(rec: CudaVariants, orig):
  """solver._JTDACJ_sparse: the CPU builds the elliptic-cone kernel with block_dim 1
  (threads_per_group = 1 on the CPU), CUDA with _JTDAJ_THREADS_PER_GROUP, launched at that
  block_dim (also its module default, which get_suggested_block_size loads)."""
  from mujoco.mjx.third_party.mujoco_warp._src import solver

  def twin(compact, cone_type, max_condim, block_dim=None):
    args = (compact, cone_type, max_condim) + (() if block_dim is None else (block_dim,))
    k = orig(*args)
    if block_dim == 1:
      rec.cpu_only.add(id(k.module))
      n = solver._JTDAJ_THREADS_PER_GROUP
      cuda = orig(compact, cone_type, max_condim, n)
      rec.compile(cuda.module, n)
    return k
  return twin


def _solve_ld_twin(rec: CudaVariants, orig):
  """smooth._solve_LD_sparse launches with block_dim 1 on the CPU and
  m.block_dim.solve_LD_sparse_fused on CUDA."""
  def twin(m, *args, **kwargs):
    return rec.forced(m.block_dim.solve_LD_sparse_fused, orig, m, *args, **kwargs)
  return twin


def _mjw(name):
  import importlib
  return lambda: importlib.import_module(f"mujoco.mjx.third_party.mujoco_warp._src.{name}")


# Where mujoco_warp's Python branches on wp.get_device() in a way that changes a kernel or its
# block_dim (grep is_cuda / is_cpu in mujoco_warp/_src). The others change launch sizes only:
# solver's sm_count, collision_convex's _ccd_grid_size; graph_conditional is off in MJX.
_TWINS = ((_mjw("solver"), "_JTDACJ_sparse", _jtdaj_twin),
          (_mjw("smooth"), "_solve_LD_sparse", _solve_ld_twin))


# -------------------------------------------------------------------------------- programs
def run_oracles(num_envs: int, log=print):
  """One oracle episode per ORACLE_TASKS entry, physics executor, lockstep (the queue's runner
  steps the same World programs)."""
  from benchmarks import oracles
  from vimajax.world import World, WorldConfig
  world = World(WorldConfig(impl="warp", num_envs=num_envs))
  for task, level in ORACLE_TASKS:
    t = time.time()
    r = oracles.run_group(level, [task], seeds=1, num_envs=num_envs, executor="physics",
                          world=world, queue=1, log=log)
    log(f"oracles {task}: success {r['cells'][task]['success']}/1 in {time.time() - t:.0f} s")


def run_gen(num_envs: int, log=print):
  """The generation source (physics rollout, Warp renderer frames, device object views)."""
  from vimajax.data import schema
  from vimajax.sim_source import make_episode_source
  t = time.time()
  src = make_episode_source(schema.DataConfig(), num_envs, "warp")
  try:
    reqs = [schema.EpisodeRequest(task, level, 1, 0) for task, level in GEN_REQUESTS[:num_envs]]
    batch = src.generate(reqs)
  finally:
    src.close()
  log(f"gen: success {batch['success'].tolist()} in {time.time() - t:.0f} s")


RUNNERS = {"oracles": run_oracles, "gen": run_gen}


def pack(root: str, out: str) -> int:
  """tar.gz of root's binaries and .meta files (no sources), paths relative to root. -> bytes."""
  os.makedirs(os.path.dirname(out), exist_ok=True)
  tmp = out + ".part"
  with tarfile.open(tmp, "w:gz", compresslevel=9) as tar:
    for d, _, files in sorted(os.walk(root)):
      for f in sorted(files):
        if f.endswith((".cubin", ".ptx", ".meta")):
          p = os.path.join(d, f)
          tar.add(p, arcname=os.path.relpath(p, root))
  os.replace(tmp, out)
  return os.path.getsize(out)


def build(programs, out: str, num_envs: int = 2, formats=("cubin",), log=print) -> dict:
  import warp as wp
  t0 = time.time()
  wp.init()
  with tempfile.TemporaryDirectory(prefix="warp_aot_") as root:
    rec = CudaVariants(os.path.join(root, wp.config.version), formats, log).install()
    try:
      for p in programs:
        RUNNERS[p](num_envs, log)
    finally:
      rec.uninstall()
    size = pack(root, out)
  info = dict(modules=len(rec.done), failed=len(rec.failed), guessed=sorted(rec.guessed),
              bytes=size, seconds=time.time() - t0, formats=formats, out=out)
  log(f"warp_aot: {info['modules']} module variants for sm_{ARCH} ({'+'.join(formats)}), "
      f"{len(rec.failed)} failed, {len(rec.guessed)} with a guessed block_dim; {out} "
      f"{size / 2**20:.1f} MiB; {info['seconds']:.0f} s")
  return info


def main(argv=None) -> int:
  p = argparse.ArgumentParser(prog="scripts/warp_aot.py", description=__doc__.split("\n")[0])
  p.add_argument("--programs", default=",".join(PROGRAMS), help=f"comma list of {PROGRAMS}")
  p.add_argument("--out", default=OUT)
  p.add_argument("--num-envs", type=int, default=2)
  p.add_argument("--formats", default="cubin,ptx",
                 help="cubin (what Warp loads under a driver older than its CUDA 13.4, e.g. 580) "
                      "and/or ptx (what it loads under a newer one)")
  a = p.parse_args(argv)
  programs = [s for s in a.programs.split(",") if s]
  formats = [s for s in a.formats.split(",") if s]
  bad = [s for s in programs if s not in RUNNERS] + [s for s in formats if s not in FORMATS]
  if bad or not formats:
    print(f"error: unknown programs or formats {bad}; valid: {', '.join(PROGRAMS)} and "
          f"{', '.join(FORMATS)}", file=sys.stderr)
    return 2
  info = build(programs, a.out, a.num_envs, formats, log=lambda m: print(m, flush=True))
  return 1 if info["failed"] else 0


if __name__ == "__main__":
  sys.exit(main())
