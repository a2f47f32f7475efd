"""Orbax checkpoints of the train state: the latest (async) and the best by validation accuracy.

Layout under the workdir:
  checkpoints/latest/<step>/   the most recent save (max_to_keep=1, written asynchronously)
  checkpoints/best/<step>/     the save with the highest validation action-accuracy
  checkpoints/best.json        {"step": s, "val_acc": a} of the best save

Orbax writes into a temporary directory and renames it when complete, so a process killed with
SIGKILL mid-save leaves the previous checkpoint intact and the partial one is ignored (and cleaned)
on the next start. The data order is a function of (seed, step), so restoring the state and its step
resumes the same sample stream.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import jax
import orbax.checkpoint as ocp


class Checkpointer:
  """Two orbax managers (latest, best) over one pytree state."""

  def __init__(self, workdir: str | Path, keep_best: bool = True, use_async: bool = True):
    root = Path(workdir).absolute() / "checkpoints"
    self.root = root
    opts = lambda: ocp.CheckpointManagerOptions(max_to_keep=1, create=True,
                                                enable_async_checkpointing=use_async)
    self.latest = ocp.CheckpointManager(root / "latest", options=opts())
    self.best = ocp.CheckpointManager(root / "best", options=opts()) if keep_best else None
    self._best_file = root / "best.json"
    self.best_value = -math.inf
    if self._best_file.exists() and self.best is not None and self.best.latest_step() is not None:
      info = json.loads(self._best_file.read_text())
      if info.get("step") == self.best.latest_step():
        self.best_value = float(info["val_acc"])

  def latest_step(self) -> int | None:
    return self.latest.latest_step()

  def save_latest(self, step: int, state) -> None:
    """Asynchronous save (returns once device arrays are copied; the write continues)."""
    if self.latest.latest_step() == step:
      return
    self.latest.save(step, args=ocp.args.StandardSave(state))

  def maybe_save_best(self, step: int, state, val_acc: float) -> bool:
    """Saves `state` as the best if val_acc beats the best so far; -> whether it did."""
    if self.best is None or not val_acc > self.best_value:
      return False
    self.best.wait_until_finished()
    self.best.save(step, args=ocp.args.StandardSave(state), force=True)
    self.best.wait_until_finished()
    self.best_value = float(val_acc)
    tmp = self._best_file.with_suffix(".tmp")
    tmp.write_text(json.dumps({"step": int(step), "val_acc": float(val_acc)}))
    tmp.replace(self._best_file)
    return True

  def restore_latest(self, like):
    """-> (state, step) from the latest checkpoint, shaped and sharded like `like`; None if none."""
    step = self.latest.latest_step()
    if step is None:
      return None
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
    return self.latest.restore(step, args=ocp.args.StandardRestore(abstract)), step

  def restore_best(self, like):
    """-> (state, step) of the best checkpoint, or None."""
    if self.best is None or self.best.latest_step() is None:
      return None
    step = self.best.latest_step()
    abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
    return self.best.restore(step, args=ocp.args.StandardRestore(abstract)), step

  def wait(self) -> None:
    self.latest.wait_until_finished()
    if self.best is not None:
      self.best.wait_until_finished()

  def close(self) -> None:
    self.wait()
    self.latest.close()
    if self.best is not None:
      self.best.close()
