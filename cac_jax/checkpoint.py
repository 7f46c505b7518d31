"""Orbax checkpoints of whole runs (`cac_jax.train.RunState`, with or without a seed axis).

Atomicity: on a local file system orbax (0.12, `AtomicityMode.AUTO` -> `AtomicRenameTemporaryPath`)
writes step N into '<directory>/N.orbax-checkpoint-tmp-<id>' (tensorstore fsyncs the array files),
adds 'commit_success.txt' and only then renames the directory to '<directory>/N'. Step listing
ignores the temporary names, so a save killed at any point leaves the previous checkpoint as the
newest one; `tests/test_reliability.py` kills a save just before that rename and checks it.

A finished checkpoint can still be damaged afterwards (a truncated or deleted array file, a lost
metadata file, a disk filled by something else). `restore_newest` walks back from the newest step
to the newest one that restores and reports each step it skipped with a one-line reason;
`set_aside` renames a skipped step out of orbax's view ('N.unreadable') instead of deleting it.
"""
from __future__ import annotations

import contextlib
import gc
import os
import sys
from typing import NamedTuple, Optional

import jax
import orbax.checkpoint as ocp

UNREADABLE_SUFFIX = ".unreadable"


class Skipped(NamedTuple):
    """A checkpoint that did not restore: its step and a one-line reason."""
    step: int
    reason: str


class NoReadableCheckpoint(RuntimeError):
    """Every checkpoint under a directory failed to restore. `skipped` lists why, newest first."""

    def __init__(self, directory: str, skipped: list[Skipped]):
        self.directory = directory
        self.skipped = skipped
        listing = "; ".join(f"update {s.step}: {s.reason}" for s in skipped)
        super().__init__(f"no checkpoint under {directory} can be restored ({listing})")


def describe_error(err: BaseException, limit: int = 240) -> str:
    """The innermost cause of `err` as 'Type: first line', at most `limit` characters.

    Orbax wraps tensorstore's precise complaint ('OUT_OF_RANGE: ... byte range ... not valid for
    value of size 100') in a generic exception whose message is a page of tensorstore spec."""
    inner, seen = err, set()
    while id(inner) not in seen and (inner.__cause__ or inner.__context__) is not None:
        seen.add(id(inner))
        inner = inner.__cause__ or inner.__context__
    lines = [ln.strip() for ln in str(inner).splitlines() if ln.strip()]
    text = f"{type(inner).__name__}: {lines[0] if lines else '(no message)'}"
    return text if len(text) <= limit else text[:limit - 3] + "..."


@contextlib.contextmanager
def _quiet_unraisable():
    """Orbax reads arrays in concurrent coroutines; when one fails, the others' exceptions surface
    as 'Exception ignored in <coroutine>' tracebacks (hundreds of lines) at garbage collection.
    Swallow those while a restore attempt runs: the attempt's own exception carries the reason."""
    previous = sys.unraisablehook
    sys.unraisablehook = lambda unraisable: None
    try:
        yield
    finally:
        gc.collect()
        sys.unraisablehook = previous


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

    def all_steps(self) -> list[int]:
        return sorted(int(s) for s in self._manager.all_steps())

    def step_path(self, step: int) -> str:
        return os.path.join(self.directory, str(int(step)))

    def restore(self, like, step: Optional[int] = None):
        """Restore into the structure (and dtypes/shapes) of `like`; the latest step by default.

        like: a pytree of arrays or of `jax.ShapeDtypeStruct`s (e.g. from `jax.eval_shape`)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint under {self.directory}")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        return self._manager.restore(step, args=ocp.args.StandardRestore(abstract))

    def restore_newest(self, like):
        """The newest checkpoint that restores: (step, state, skipped), skipped = [Skipped] for the
        newer steps that did not restore, newest first. Nothing is moved or deleted here.

        Raises FileNotFoundError if there is no checkpoint, NoReadableCheckpoint if none restores.
        """
        steps = self.all_steps()
        if not steps:
            raise FileNotFoundError(f"no checkpoint under {self.directory}")
        skipped = []
        for step in reversed(steps):
            item_dir = os.path.join(self.step_path(step), "default")
            if not os.path.isdir(item_dir):
                skipped.append(Skipped(step, f"its state directory {item_dir} is missing"))
                continue
            try:
                with _quiet_unraisable():
                    state = self.restore(like, step)
            except Exception as err:  # any failure to read this step is a reason to try an older one
                skipped.append(Skipped(step, describe_error(err)))
                continue
            return step, state, skipped
        raise NoReadableCheckpoint(self.directory, skipped)

    def set_aside(self, step: int) -> str:
        """Rename checkpoint `step` to '<step>.unreadable' (then '.unreadable-2', ...) so that orbax
        no longer lists it and a later save of the same step is not skipped. Returns the new path."""
        source = self.step_path(step)
        target, n = source + UNREADABLE_SUFFIX, 1
        while os.path.exists(target):
            n += 1
            target = f"{source}{UNREADABLE_SUFFIX}-{n}"
        os.rename(source, target)
        self._manager.reload()
        return target

    def close(self):
        self._manager.close()

