"""Rendering a list of images for the simulator source (`vimajax.sim_source`).

An *item* is one image pair (front + top) of one env: (layout, qpos [nq] or None for the layout
poses, mode "obs" | "scene" | "object", obj_ids int [S] for its object view). Two renderers share
`render(items, need_rgb) -> dict`:
  seg      uint8 [M, V, H, W]      every item
  rgb      uint8 [R, V, H, W, 3]   only the items with need_rgb (compact)
  rgb_row  list[int] [M]           row of item i in rgb, -1 where not kept
  bbox / crop / mask / index       [M, V, S, ...] object views (only when `device_views`)
(arrays from CpuItems; from WarpItems `per_episode.ChunkRows`, which read the same by row).
* `CpuItems`: `render.CpuRenderer` one item at a time on a private thread (its GL context lives
  there); the writer cuts the object views on the host.
* `WarpItems`: `render.WarpRenderer` on the device, items in chunks of `num_envs` (the render
  context's world count), one compiled program per mode group, two chunks in flight (the next
  renders while the last is fetched); each output stays the arrays its chunks were fetched into
  (no copy into one array: that copy took 12.2 s per 16,384-episode call on the H200 host in
  session 22, mostly first-touch page faults); object views by
  `data.objects.object_views_jax` on the device (bit-identical to the host rule).
`last_render_s` is the wall time of the last call and `last_parts` its split (for the benchmark
profile; env VIMAJAX_RENDER_SPLIT=1 also splits WarpItems' device time into frames and views).
"""
from __future__ import annotations

import concurrent.futures
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from vimajax.per_episode import ChunkRows

VIEWS = ("front", "top")
VIEW_BATCH = 256  # images per lax.map step of the device object views (bounds their memory)
SPLIT_ENV = "VIMAJAX_RENDER_SPLIT"  # "1": time rendering and object views apart (WarpItems)


class CpuItems:
  device_views = False

  def __init__(self, world, num_envs, cfg):
    from vimajax.render import CpuRenderer
    self.world, self.cfg = world, cfg
    self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="sim-render")
    self._r = self._pool.submit(CpuRenderer, world, cfg.height, cfg.width).result()
    self.last_render_s = 0.0

  def close(self):
    self._pool.submit(self._r.close).result()
    self._pool.shutdown()

  def render(self, items, need_rgb):
    t0 = time.perf_counter()
    H, W, V = self.cfg.height, self.cfg.width, len(VIEWS)
    seg = np.zeros((len(items), V, H, W), np.uint8)
    keep = [i for i, n in enumerate(need_rgb) if n]
    rgb = np.zeros((len(keep), V, H, W, 3), np.uint8)
    row = [-1] * len(items)
    for r, i in enumerate(keep):
      row[i] = r
    for i, (lay, qpos, mode, _) in enumerate(items):
      out = self._pool.submit(self._r.render_one, lay, qpos, mode).result()
      seg[i] = np.stack([out["segm"][v] for v in VIEWS])
      if row[i] >= 0:
        rgb[row[i]] = np.stack([out["rgb"][v] for v in VIEWS])
    self.last_render_s = time.perf_counter() - t0
    return dict(seg=seg, rgb=rgb, rgb_row=row)


class WarpItems:
  device_views = True

  def __init__(self, world, num_envs, cfg):
    from vimajax.render import WarpRenderer
    self.world, self.cfg, self.n = world, cfg, num_envs
    self.r = WarpRenderer(world, num_envs, cfg.height, cfg.width)
    self._fns = {}
    self.last_render_s = 0.0
    self.last_parts = {}
    self.split = os.environ.get(SPLIT_ENV, "") not in ("", "0")

  def close(self):
    pass

  def _fn(self, mode):
    key = (mode, self.split)
    if key not in self._fns:
      from mujoco import mjx
      from vimajax.data.objects import object_view_jax
      w, S, C = self.world, self.cfg.max_objects, self.cfg.crop

      def state(lay, qpos, at_layout):
        st = w.reset(lay)
        q = jnp.where(at_layout, st.data.qpos, qpos)
        return st.replace(data=mjx.kinematics(w.model(st), st.data.replace(qpos=q)))

      def views(args):
        img, sg, ids = args  # [V, H, W, 3], [V, H, W], [S]
        out = [object_view_jax(img[v], sg[v], ids, S, C) for v in range(len(VIEWS))]
        return {k: jnp.stack([o[k] for o in out]) for k in out[0]}

      def frames(lays, qpos, at_layout):
        states = jax.vmap(state)(lays, qpos, at_layout)
        out = self.r.render(states, mode)
        rgb = jnp.stack([out["rgb"][v] for v in VIEWS], 1)
        seg = jnp.stack([out["segm"][v] for v in VIEWS], 1)
        return dict(rgb=rgb, seg=seg)

      def all_views(rgb, seg, ids):
        return jax.lax.map(views, (rgb, seg, ids), batch_size=min(VIEW_BATCH, rgb.shape[0]))

      def fn(lays, qpos, at_layout, ids):
        f = frames(lays, qpos, at_layout)
        return dict(f, **all_views(f["rgb"], f["seg"], ids))

      # split: the same two halves as two programs, for the profile (see `render`)
      self._fns[key] = (jax.jit(frames), jax.jit(all_views)) if self.split else jax.jit(fn)
    return self._fns[key]

  def render(self, items, need_rgb):
    t0 = time.perf_counter()
    M, V, S = len(items), len(VIEWS), self.cfg.max_objects
    H, W, C = self.cfg.height, self.cfg.width, self.cfg.crop
    keep = [i for i, n in enumerate(need_rgb) if n]
    row = [-1] * M
    for r, i in enumerate(keep):
      row[i] = r
    # The outputs stay the arrays each chunk was fetched into (`ChunkRows`): item i is local row
    # local[i] of chunk chunk[i] (rgb row r: of rgb_chunk[r]); nothing is copied into one array.
    shapes = dict(seg=((V, H, W), np.uint8), bbox=((V, S, 4), np.int16),
                  crop=((V, S, C, C, 3), np.uint8), mask=((V, S), bool), index=((V, S), np.int8))
    got = {k: [] for k in shapes}
    chunk_of, local_of = np.full(M, -1, np.int64), np.full(M, -1, np.int64)
    rgb_got, rgb_chunk, rgb_local = [], np.full(len(keep), -1, np.int64), np.full(len(keep), -1)
    # "obs" and "scene" draw the same way; "object" hides plane and table
    # Items whose RGB is kept go first in their group, so that the chunks after them need no RGB
    # fetched from the device (a 4096-item chunk's RGB is 0.8 GB).
    groups = {"obs": [i for i, it in enumerate(items) if it[2] != "object"],
              "object": [i for i, it in enumerate(items) if it[2] == "object"]}
    groups = {m: sorted(sel, key=lambda i: row[i] < 0) for m, sel in groups.items()}
    nq = self.world.m.nq
    parts = dict(prep=0.0, dispatch=0.0, device=0.0, fetch=0.0, copy=0.0)
    if self.split:
      parts.update(device_render=0.0, device_views=0.0)

    def finish(chunk, dev, rows):
      """Waits for a dispatched chunk, fetches it and files its arrays under the outputs."""
      t1 = time.perf_counter()
      jax.block_until_ready(dev)
      t2 = time.perf_counter()
      out = jax.device_get(dev)
      t3 = time.perf_counter()
      m, c = len(chunk), len(got["seg"])
      for k in got:
        got[k].append(out[k])
      chunk_of[chunk], local_of[chunk] = c, np.arange(m)
      if rows:
        src, dst = np.asarray([j for j, _ in rows]), np.asarray([r for _, r in rows])
        img = out["rgb"]
        if 2 * len(rows) < len(img):  # a few kept: copy them out rather than hold the whole chunk
          img, src = img[src], np.arange(len(src))
        rgb_chunk[dst], rgb_local[dst] = len(rgb_got), src
        rgb_got.append(img)
      t4 = time.perf_counter()
      for k, dt in zip(("device", "fetch", "copy"), (t2 - t1, t3 - t2, t4 - t3)):
        parts[k] += dt

    # Two chunks in flight: chunk k+1 is prepared and dispatched (JAX dispatches asynchronously)
    # before chunk k is fetched and copied, and each chunk's device-to-host copies are queued at
    # dispatch, so the host work and the transfers of one chunk overlap the next one's rendering.
    # "device" is then the time spent waiting for a chunk's rendering after the previous chunk's
    # host work. With `split` (env VIMAJAX_RENDER_SPLIT=1, for the profile) each chunk runs as two
    # programs, frames then object views, each waited for at dispatch: "device_render" and
    # "device_views" are their device times, "device" ~ 0, and nothing of the device overlaps the
    # host work of the previous chunk any more (slower overall; the default is one program).
    pending = None
    for mode, sel in groups.items():
      for s in range(0, len(sel), self.n):
        t = time.perf_counter()
        chunk = sel[s:s + self.n]
        pad = chunk + [chunk[-1]] * (self.n - len(chunk))
        lays = jax.tree.map(lambda *x: np.stack(x), *[items[i][0] for i in pad])
        qpos = np.stack([np.zeros(nq, np.float32) if items[i][1] is None else items[i][1]
                         for i in pad]).astype(np.float32)
        at_layout = np.asarray([items[i][1] is None for i in pad])
        ids = np.stack([np.asarray(items[i][3], np.int32) for i in pad])
        rows = [(j, row[i]) for j, i in enumerate(chunk) if row[i] >= 0]
        if self.split:
          render_fn, views_fn = self._fn(mode)
          t_d = time.perf_counter()
          dev = jax.block_until_ready(render_fn(lays, qpos, at_layout))
          t_r = time.perf_counter()
          dev.update(jax.block_until_ready(views_fn(dev["rgb"], dev["seg"], ids)))
          t_v = time.perf_counter()
          parts["device_render"] += t_r - t_d
          parts["device_views"] += t_v - t_r
          t += t_v - t_d  # prep: host work only
        else:
          t_d = time.perf_counter()
          parts["prep"] += t_d - t
          dev = self._fn(mode)(lays, qpos, at_layout, ids)
          t = time.perf_counter()
          parts["dispatch"] += t - t_d  # ~0 if the call returns before the device is done
        dev = {k: v for k, v in dev.items() if k != "rgb" or rows}
        for v in dev.values():
          v.copy_to_host_async()
        parts["prep"] += time.perf_counter() - t
        if pending is not None:
          finish(*pending)
        pending = (chunk, dev, rows)
    if pending is not None:
      finish(*pending)
    # seconds of the last call: host prep, the jitted call (dispatch), waiting for the device,
    # fetch, filing ("copy": only the few kept RGB rows of a mostly unkept chunk are copied now)
    self.last_parts = parts
    self.last_render_s = time.perf_counter() - t0
    res = {k: ChunkRows(got[k], chunk_of, local_of, *shapes[k]) for k in got}
    res["rgb"] = ChunkRows(rgb_got, rgb_chunk, rgb_local, (V, H, W, 3), np.uint8)
    return dict(res, rgb_row=row)
