"""Orbax checkpoints of whole runs (`cac_jax.train.RunState`, with or without a seed axis).

Orbax writes each step into a temporary directory and renames it when complete, so a crash during
a save leaves the previous checkpoint intact; `latest_step` only ever sees finished ones.
"""
from __future__ import annotations

import os
from typing import Optional

import jax
import orbax.checkpoint as ocp


class Checkpointer:
    """Keeps the `keep` most recent checkpoints of a run under `directory`, indexed by update step."""

    def __init__(self, directory: str, keep: int = 2):
        self.directory = os.path.abspath(directory)
        self._manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True))

    def save(self, step: int, state) -> None:
        self._manager.save(int(step), args=ocp.args.StandardSave(state))
        self._manager.wait_until_finished()

    def latest_step(self) -> Optional[int]:
        return self._manager.latest_step()

    def restore(self, like, step: Optional[int] = None):
        """Restore into the structure (and dtypes/shapes) of `like`; the latest step by default."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint under {self.directory}")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        return self._manager.restore(step, args=ocp.args.StandardRestore(abstract))

    def close(self):
        self._manager.close()


def save_params(path: str, params) -> None:
    """Save one pytree (e.g. the final policy parameters) to its own checkpoint directory."""
    ckpt = ocp.StandardCheckpointer()
    ckpt.save(os.path.abspath(path), params, force=True)
    ckpt.wait_until_finished()


def load_params(path: str, like=None):
    ckpt = ocp.StandardCheckpointer()
    if like is None:
        return ckpt.restore(os.path.abspath(path))
    return ckpt.restore(os.path.abspath(path), jax.tree.map(ocp.utils.to_shape_dtype_struct, like))
