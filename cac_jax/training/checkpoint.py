"""Orbax checkpoints of whole runs (`cac_jax.training.train.RunState`, with or without a seed axis).

Atomicity: on a local file system orbax (0.12, `AtomicityMode.AUTO` -> `AtomicRenameTemporaryPath`)
writes step N into '<directory>/N.orbax-checkpoint-tmp-<id>' (tensorstore fsyncs the array files),
adds 'commit_success.txt' and only then renames the directory to '<directory>/N'. Step listing
ignores the temporary names, so a save killed at any point leaves the previous checkpoint as the
newest one; `tests/test_reliability.py` kills a save just before that rename and checks it.

A finished checkpoint can still be damaged afterwards (a truncated or deleted array file, a lost
metadata file, a disk filled by something else). `restore_newest` walks back from the newest step
to the newest one that restores and reports each step it skipped with a one-line reason;
`set_aside` renames a skipped step out of orbax's view ('N.unreadable') instead of deleting it.

A checkpoint can also be damaged without orbax noticing: bytes changed inside an array file, or a
lost chunk that tensorstore reads back as its fill value (zeros), restore "successfully" into
values that were never saved. So every save records a content digest of the state first: per leaf,
sha256 over '<dtype.str>|<shape>\n' and the leaf's bytes in C order, keyed by the leaf's tree path
(`state_digest`), written atomically to '<directory>/digests/<step>.json' *before* orbax writes the
step (a kill in between leaves a digest without a step, which the next save of that step
replaces; never a step without its digest). `restore` recomputes the digest of what it read and
raises `DigestMismatch` if any leaf differs, so `restore_newest` treats the step like an unreadable
one. A step with no digest file (saved before digests existed) restores unchecked.

Once orbax has committed the step, the same digest file also records every file of the step
directory ('files': relative path -> size and sha256, `files_digest`). `restore` compares the files
with it *before* orbax opens them: a truncated, garbled or missing file is refused in one line that
names it, and orbax never reads it. That matters beyond the reason: orbax reads the arrays in
concurrent coroutines and, when one read fails, closes its event loop with the others still in
flight, so their later failures print tracebacks from tensorstore's threads ('RuntimeError: Event
loop is closed') and asyncio's ('Task exception was never retrieved') at random moments, even after
the one-line refusal. A step without that record (saved before it existed, or killed between the
commit and the record) goes straight to orbax; there `_draining_event_loops` makes each event loop
orbax opens wait for its remaining tasks before it closes, so those reads finish (and their
errors are collected) while the loop still runs: nothing reaches the console.
`tests/test_reliability3.py` holds reads in flight on purpose while one fails, and runs a real
`experiments.train --resume` with every checkpoint garbled.

Cost (2-core CPU, a csac-lcb run state of 4 seeds with its defaults: 86 arrays, 48.8 MB with the
Adam moments): `state_digest` 0.08 s, against 0.4-0.5 s for orbax's own save and 84 s for a chunk of
only 100 updates; docs/design.md, "Reliability decisions", has the numbers. The file digests of a
state that size (86 arrays of random float32, 46.6 MB on disk) take 0.12 s after the save and 0.07 s
to check before a restore.
"""
from __future__ import annotations

import asyncio
import contextlib
import gc
import hashlib
import json
import logging
import os
import shutil
import sys
import threading
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple, Optional

import jax
import numpy as np
import orbax.checkpoint as ocp

from cac_jax.io import DiskFull, atomic_write_json, free_bytes, is_disk_full

UNREADABLE_SUFFIX = ".unreadable"
DIGESTS_DIR = "digests"  # <directory>/digests/<step>.json: the content digest of each saved step
DIGEST_SCHEME = "cac-state-sha256-v1"
# loggers that print tracebacks (or pages of tensorstore spec) while a damaged step is tried
_NOISY_LOGGERS = ("absl", "orbax", "asyncio", "jax", "tensorstore")
# how long a closing event loop of a failed restore waits for its remaining reads (local files: ms)
DRAIN_TIMEOUT_S = 60.0
log = logging.getLogger(__name__)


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


class DigestMismatch(ValueError):
    """A restored state whose content digest differs from the one recorded when it was saved."""


def state_digest(state) -> dict[str, str]:
    """{leaf path: sha256 hex} of a pytree of arrays (device arrays are fetched to the host once).

    Each leaf hashes '<dtype.str>|<comma-separated shape>\n' then its bytes in C order, so a
    change of value, dtype or shape changes it; the path is `jax.tree_util.keystr` of the leaf."""
    leaves = jax.tree_util.tree_flatten_with_path(state)[0]
    host = jax.device_get([leaf for _, leaf in leaves])
    # hashlib releases the GIL on large buffers: the leaves hash in parallel on a many-core host
    with ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1))) as pool:
        digests = list(pool.map(_leaf_sha256, host))
    return {jax.tree_util.keystr(path): d for (path, _), d in zip(leaves, digests)}


def _leaf_sha256(value) -> str:
    a = np.ascontiguousarray(np.asarray(value))
    h = hashlib.sha256(f"{a.dtype.str}|{','.join(map(str, a.shape))}\n".encode())
    h.update(memoryview(a.reshape(-1).view(np.uint8)))
    return h.hexdigest()


def digest_problem(recorded: dict, actual: dict) -> Optional[str]:
    """None if the digests agree, else one line saying which leaves differ."""
    if recorded == actual:
        return None
    differ = sorted(k for k in set(recorded) | set(actual) if recorded.get(k) != actual.get(k))
    return (f"content digest mismatch: {len(differ)} of {len(actual)} arrays differ from what was saved "
            f"(first: {differ[0]})")


def files_digest(step_dir: str) -> dict[str, dict]:
    """{path relative to `step_dir`: {"size": bytes, "sha256": hex}} of every file under it."""
    paths = sorted(os.path.join(root, name) for root, _, names in os.walk(step_dir) for name in names)
    with ThreadPoolExecutor(max_workers=max(1, min(8, os.cpu_count() or 1))) as pool:
        digests = list(pool.map(_file_sha256, paths))
    return {os.path.relpath(p, step_dir): {"size": size, "sha256": d} for p, (size, d) in zip(paths, digests)}


def _file_sha256(path: str) -> tuple[int, str]:
    h, size = hashlib.sha256(), 0
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
            size += len(block)
    return size, h.hexdigest()


def files_problem(step_dir: str, recorded: dict) -> Optional[str]:
    """None if every file recorded for a step is there with its size and sha256, else one line
    naming the first file that is not (files orbax did not write, if any, are not looked at)."""
    bad = []
    for rel in sorted(recorded):
        path, want = os.path.join(step_dir, rel), recorded[rel]
        try:
            size = os.path.getsize(path)
        except OSError:
            bad.append(f"{rel} is missing")
            continue
        if size != want["size"]:
            bad.append(f"{rel} has {size} bytes, {want['size']} when saved")
        elif _file_sha256(path)[1] != want["sha256"]:
            bad.append(f"{rel}: its bytes changed (sha256)")
    if not bad:
        return None
    more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
    return (f"content digest mismatch: {len(bad)} of {len(recorded)} files differ from what was saved, "
            f"first {bad[0]}{more}")


def _drain_then_close(loop, close):
    """`loop.close` for a loop orbax made: first run it until its remaining tasks are done (their
    exceptions retrieved), so no tensorstore callback meets a closed loop later."""
    def draining_close():
        if not loop.is_closed() and not loop.is_running():
            pending = [t for t in asyncio.all_tasks(loop) if not t.done()]
            if pending:
                log.debug("a restore left %d task(s) running; waiting for them before closing", len(pending))
                with contextlib.suppress(Exception):
                    loop.run_until_complete(asyncio.wait(pending, timeout=DRAIN_TIMEOUT_S))
            for task in pending:
                if task.done() and not task.cancelled() and task.exception() is not None:
                    log.debug("a read after the failing one: %s", describe_error(task.exception()))
        close()
    return draining_close


class _DrainingPolicy(asyncio.AbstractEventLoopPolicy):
    """The current event loop policy, except that its new loops drain before they close."""

    def __init__(self, inner):
        self._inner = inner

    def new_event_loop(self):
        loop = self._inner.new_event_loop()
        try:
            loop.close = _drain_then_close(loop, loop.close)
        except AttributeError:  # a loop class without an instance dict (uvloop): left as it is
            pass
        return loop

    def get_event_loop(self):
        return self._inner.get_event_loop()

    def set_event_loop(self, loop):
        return self._inner.set_event_loop(loop)

    def get_child_watcher(self):  # Python < 3.14
        return self._inner.get_child_watcher()

    def set_child_watcher(self, watcher):
        return self._inner.set_child_watcher(watcher)


@contextlib.contextmanager
def _draining_event_loops():
    """While a restore runs, the event loops orbax creates (`asyncio_utils.run_sync`: a fresh loop,
    `run_until_complete`, `close`) finish their tasks before closing (see the module docstring)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the policy API, deprecated in 3.14
        inner = asyncio.get_event_loop_policy()
        asyncio.set_event_loop_policy(_DrainingPolicy(inner))
    try:
        yield
    finally:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            asyncio.set_event_loop_policy(inner)


def _join_orbax_threads(timeout: float = DRAIN_TIMEOUT_S) -> None:
    """Wait for orbax's own worker threads of a failed save (each logs its exception with a
    traceback when it ends; `wait_until_finished` raises the first one while the others still run).
    Orbax's long-lived event loop thread is a plain threading.Thread and is not waited for."""
    deadline = time.monotonic() + timeout
    for thread in threading.enumerate():
        if thread is not threading.current_thread() and type(thread).__module__.startswith("orbax."):
            thread.join(max(0.0, deadline - time.monotonic()))


@contextlib.contextmanager
def _quiet_loggers():
    """Orbax and tensorstore log a failed read (an error line, a page of spec, asyncio's 'Event
    loop is closed' from coroutines cancelled with it) besides raising it; the exception is what
    the caller reports, in one line, so those loggers are silenced while an attempt runs."""
    saved = []
    for name in _NOISY_LOGGERS:
        logger = logging.getLogger(name)
        saved.append((logger, logger.level))
        logger.setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        for logger, level in saved:
            logger.setLevel(level)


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


def checkpoint_steps_on_disk(directory: str) -> list[int]:
    """The committed steps under `directory` as orbax names them ('<step>' folders), read without
    creating anything: [] for a missing directory. Orbax writes a step under a temporary name and
    renames it when complete, so a bare-integer folder is a finished save."""
    try:
        names = os.listdir(directory)
    except (FileNotFoundError, NotADirectoryError):
        return []
    return sorted(int(n) for n in names if n.isdigit() and os.path.isdir(os.path.join(directory, n)))


class Checkpointer:
    """Keeps the `keep` most recent checkpoints of a run under `directory`, indexed by update step."""

    def __init__(self, directory: str, keep: int = 2):
        self.directory = os.path.abspath(directory)
        self._manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True))

    def digest_path(self, step: int) -> str:
        return os.path.join(self.directory, DIGESTS_DIR, f"{int(step)}.json")

    def save(self, step: int, state) -> None:
        """Save `state` as step `step`: its content digest first, then orbax's atomic write, then
        the digest of the files orbax wrote (added to the same record).

        A save that fails leaves no trace: orbax's temporary directory and the step's digest record
        are removed and the earlier checkpoints are as they were. A full disk raises DiskFull, one
        line naming the step's directory, about the bytes it needs (the newest checkpoint's size on
        disk, else the state's) and the bytes free. Orbax's writer tasks are drained and their logs
        kept off the console while the save runs (the exception says what went wrong)."""
        step = int(step)
        new = step not in self.all_steps()  # orbax skips an existing step; its digest must stay
        try:
            if new:
                os.makedirs(os.path.join(self.directory, DIGESTS_DIR), exist_ok=True)
                entry = {"scheme": DIGEST_SCHEME, "step": step, "leaves": state_digest(state)}
                atomic_write_json(self.digest_path(step), entry, indent=0)
            with _quiet_loggers(), _quiet_unraisable(), _draining_event_loops():
                try:
                    self._manager.save(step, args=ocp.args.StandardSave(state))
                    self._manager.wait_until_finished()
                except Exception:
                    _join_orbax_threads()  # the first failure is raised while others still log theirs
                    raise
            if new and step in self.all_steps():
                entry["files"] = files_digest(self.step_path(step))
                atomic_write_json(self.digest_path(step), entry, indent=0)
        except Exception as err:
            committed = self._discard_failed_save(step) if new else True
            if not is_disk_full(err):
                raise
            earlier = [s for s in self.all_steps() if s != step]
            if committed:
                kept = f"the checkpoint of update {step} is complete, but the record of its files is not written"
            elif earlier:
                kept = (f"the checkpoint of update {earlier[-1]} (the newest) is intact and nothing "
                        f"half-written is left")
            else:
                kept = "no checkpoint had been written before, and nothing half-written is left"
            needed = self._step_bytes(earlier[-1]) if earlier else None
            needed = needed or sum(int(np.prod(x.shape)) * np.dtype(x.dtype).itemsize
                                   for x in jax.tree.leaves(state))
            raise DiskFull(self.step_path(step), needed, free_bytes(self.directory), what="the checkpoint",
                           about=True, kept=kept) from None
        self._prune_digests()

    def _discard_failed_save(self, step: int) -> bool:
        """After a failed save of a new step: remove orbax's temporary directory of it and, unless
        the step was committed, its digest record. Returns whether the step was committed."""
        with contextlib.suppress(Exception):
            self._manager.reload()
        committed = os.path.isdir(self.step_path(step)) and step in self.all_steps()
        prefix = f"{step}."
        for name in os.listdir(self.directory) if os.path.isdir(self.directory) else []:
            if name.startswith(prefix) and "orbax-checkpoint-tmp" in name:
                shutil.rmtree(os.path.join(self.directory, name), ignore_errors=True)
        if not committed:
            with contextlib.suppress(FileNotFoundError):
                os.remove(self.digest_path(step))
        return committed

    def _step_bytes(self, step: int) -> int:
        """The bytes checkpoint `step` takes on disk."""
        total = 0
        for root, _, names in os.walk(self.step_path(step)):
            for name in names:
                with contextlib.suppress(OSError):
                    total += os.path.getsize(os.path.join(root, name))
        return total

    def _prune_digests(self) -> None:
        """Drop the digests of steps orbax's retention deleted."""
        kept = set(self.all_steps())
        folder = os.path.join(self.directory, DIGESTS_DIR)
        for name in os.listdir(folder) if os.path.isdir(folder) else []:
            stem = name[:-len(".json")] if name.endswith(".json") else ""
            if stem.isdigit() and int(stem) not in kept:
                with contextlib.suppress(FileNotFoundError):
                    os.remove(os.path.join(folder, name))

    def recorded_digest(self, step: int) -> Optional[dict]:
        """The leaf digests recorded for `step`; None for a step saved before digests existed.
        A digest file that cannot be read raises DigestMismatch (the step cannot be checked)."""
        entry = self._digest_entry(step)
        return None if entry is None else entry["leaves"]

    def recorded_files(self, step: int) -> Optional[dict]:
        """The file digests recorded for `step` ({relative path: {size, sha256}}); None for a step
        saved before they existed or whose save stopped between orbax's commit and the record."""
        entry = self._digest_entry(step)
        return None if entry is None else entry.get("files")

    def _digest_entry(self, step: int) -> Optional[dict]:
        path = self.digest_path(step)
        if not os.path.exists(path):
            return None
        try:
            with open(path) as f:
                entry = json.load(f)
            if entry.get("scheme") != DIGEST_SCHEME or not isinstance(entry["leaves"], dict):
                raise ValueError(f"unknown scheme {entry.get('scheme')!r}")
            files = entry.get("files")
            if files is not None and not all(isinstance(v, dict) and isinstance(v.get("size"), int)
                                             and isinstance(v.get("sha256"), str) for v in files.values()):
                raise ValueError("malformed file digests")
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
            raise DigestMismatch(f"its content digest {path} is unreadable ({type(err).__name__})") from None
        return entry

    def latest_step(self) -> Optional[int]:
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        return sorted(int(s) for s in self._manager.all_steps())

    def step_path(self, step: int) -> str:
        return os.path.join(self.directory, str(int(step)))

    def restore(self, like, step: Optional[int] = None):
        """Restore into the structure (and dtypes/shapes) of `like`; the latest step by default.

        like: a pytree of arrays or of `jax.ShapeDtypeStruct`s (e.g. from `jax.eval_shape`).
        Raises DigestMismatch if what was read is not what was saved (see the module docstring)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise FileNotFoundError(f"no checkpoint under {self.directory}")
        recorded = self.recorded_digest(step)
        files = self.recorded_files(step)
        if files is not None:  # checked before orbax opens anything (module docstring)
            problem = files_problem(self.step_path(step), files)
            if problem is not None:
                raise DigestMismatch(problem)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, like)
        with _quiet_loggers(), _draining_event_loops():
            state = self._manager.restore(step, args=ocp.args.StandardRestore(abstract))
        if recorded is not None:
            problem = digest_problem(recorded, state_digest(state))
            if problem is not None:
                raise DigestMismatch(problem)
        return state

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
            reason = None
            # the exception's traceback holds orbax's tasks: they are collected (and whatever they
            # log on the way dropped) before the loggers speak again
            with _quiet_loggers(), _quiet_unraisable():
                try:
                    state = self.restore(like, step)
                except Exception as err:  # any failure to read this step is a reason to try an older one
                    reason = describe_error(err)
            if reason is not None:
                skipped.append(Skipped(step, reason))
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
        digest = self.digest_path(step)
        if os.path.exists(digest):  # kept with the step it describes; a redo of the step gets its own
            os.replace(digest, os.path.join(target, "sha256.json"))
        self._manager.reload()
        return target

    def close(self):
        self._manager.close()

