"""Stopping a long run cleanly between chunks: a time limit, SIGTERM / SIGINT, and the exit status
that says "resume me".

A cluster sends SIGTERM some seconds before it kills a job, a person presses Ctrl-C, and a GPU job
ends at its wall-clock limit. In each case the driver (`experiments.train`, `experiments.sweep`)
finishes the chunk it is in, writes a checkpoint and its logs, prints one line saying how to resume,
and exits with `RESUME_EXIT`. `--resume` then continues bit for bit (every key derives from the run
key and the block index, `cac_jax.training.train`).

    with StopRequests() as stop:
        while done < steps:
            if stop.reason or budget.no_room_for(chunk_seconds):
                ...checkpoint, print resume line, return RESUME_EXIT
            state, metrics = stop.wait_for(run_chunk, state, data)

Why the chunk runs in a worker thread (`wait_for`): Python runs a signal handler only when the
main thread executes bytecode, and a compiled chunk blocks it inside XLA for minutes. With the main
thread waiting in short intervals, the first signal is seen at once (its message printed), and the
handler puts the default action back, so a second signal ends the process immediately.
"""
from __future__ import annotations

import signal
import sys
import threading
import time
from typing import Callable, Optional

import jax

RESUME_EXIT = 75  # EX_TEMPFAIL (sysexits.h): stopped early on purpose, state saved, run --resume
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class StopRequests:
    """Context manager that turns SIGTERM / SIGINT into a request to stop after the current chunk.

    `reason` is None until a signal arrives, then e.g. 'SIGTERM'. The first signal prints one line
    and restores the signal's default action, so a second one exits at once. Handlers are only
    installed in the main thread (elsewhere, e.g. under a test runner's worker, it is a no-op)."""

    def __init__(self, what: str = "the run"):
        self.what = what
        self.reason: Optional[str] = None
        self._previous = {}

    def _handle(self, signum, frame):
        name = signal.Signals(signum).name
        self.reason = name
        signal.signal(signum, signal.SIG_DFL)  # a second signal: the default action, at once
        print(f"{name}: stopping {self.what} after the current chunk (a checkpoint follows); "
              f"send it again to exit now", file=sys.stderr, flush=True)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc):
        for sig, previous in self._previous.items():
            signal.signal(sig, previous)
        self._previous.clear()
        return False

    def wait_for(self, fn: Callable, *args, poll_seconds: float = 0.2):
        """fn(*args) with its outputs ready (`jax.block_until_ready`), computed in a worker thread
        while this thread waits in `poll_seconds` steps, so that signal handlers run promptly.
        Exceptions of fn are re-raised here."""
        box = {}

        def work():
            try:
                box["value"] = jax.block_until_ready(fn(*args))
            except BaseException as err:  # handed to the caller's thread
                box["error"] = err

        worker = threading.Thread(target=work, name="cac-chunk", daemon=True)
        worker.start()
        while worker.is_alive():
            worker.join(poll_seconds)
        if "error" in box:
            raise box["error"]
        return box["value"]


class TimeBudget:
    """A wall-clock limit counted from `start` (time.time()); None = no limit.

    `no_room_for(seconds)`: True when work expected to take `seconds` (the last chunk's measured
    time, plus its evaluation) would end past the limit minus `margin` seconds (left for the
    checkpoint, the logs and the summary)."""

    def __init__(self, limit_seconds: Optional[float], start: Optional[float] = None, margin: float = 15.0):
        if limit_seconds is not None and not limit_seconds > 0:
            raise ValueError(f"--time-limit must be a positive number of seconds, got {limit_seconds!r}")
        self.limit = limit_seconds
        self.start = time.time() if start is None else start
        self.margin = margin

    def elapsed(self) -> float:
        return time.time() - self.start

    def no_room_for(self, seconds: Optional[float]) -> bool:
        if self.limit is None or seconds is None:
            return False
        return self.elapsed() + seconds > self.limit - self.margin


def resume_command(module: str, argv) -> str:
    """The command line that continues a run: `python -m <module>` with the flags it was run with
    (argv, without the program name) and --resume."""
    return " ".join(["python -m", module, *[a for a in (argv or []) if a != "--resume"], "--resume"])


def resume_line(command: str, done: int, steps: int, reason: str) -> str:
    """The one line printed when a run stops early: why, where, and the command that continues it."""
    return f"stopped at update {done} of {steps} ({reason}); checkpoint saved. Resume with: {command}"


def keep_finite_runs(new_state, old_state, alive):
    """Per run of a vmapped state ([R, ...] leaves), the new state where alive [R] is True and the
    old one elsewhere: a run whose chunk diverged keeps its last finite state while the others go
    on. A select between two whole chunks' results, outside the compiled scan (no per-seed
    `lax.cond` inside it); a stopped run still computes in later chunks, and its results are
    dropped here each time."""
    import jax.numpy as jnp

    def pick(new, old):
        mask = alive.reshape(alive.shape + (1,) * (new.ndim - 1))
        return jnp.where(mask, new, old)

    return jax.tree.map(pick, new_state, old_state)
