"""Benchmark timing: median of repeated calls (the warm-up call is the caller's, excluded), each
blocked until its device work is done, a step count cut to fit a time limit, a clock for progress
lines and a time budget, and a description of the machine the timings were taken on."""
from __future__ import annotations

import os
import platform
import time

import jax
import numpy as np


class Clock:
    """Elapsed time since the start, for progress lines and a time-budget cut-off."""

    def __init__(self, budget_s=None):
        self.start = time.perf_counter()
        self.budget_s = budget_s

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def over_budget(self) -> bool:
        return self.budget_s is not None and self.elapsed() > self.budget_s

    def log(self, message: str):
        print(f"[{self.elapsed():7.1f}s] {message}", flush=True)


def timed(fn, repeats: int):
    """Median wall time of `repeats` calls of fn(), each blocked until ready (JAX dispatches
    asynchronously: without the block a call would time only its dispatch). -> (median, times).
    Warm up (compile) before calling this: every call here is counted."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return float(np.median(times)), times


def fit_steps(requested: int, updates_per_s: float | None, num_runs: int, max_call_s: float | None) -> int:
    """The step count for one timed call: `requested`, cut so that a call predicted from a
    measured 1-seed rate (`num_runs * steps / updates_per_s`, linear in the runs: an
    over-estimate on a GPU) stays under `max_call_s`. A multiple of 50 (1000 above 1000), >= 50."""
    if max_call_s is None or not updates_per_s:
        return requested
    steps = min(requested, int(updates_per_s * max_call_s / num_runs))
    steps = steps // 1000 * 1000 if steps > 1000 else steps // 50 * 50
    return max(50, steps)


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip() + f" ({os.cpu_count()} cores visible)"
    except OSError:
        pass
    return platform.processor() or "unknown"


def git_commit() -> str:
    """`git rev-parse HEAD` of the working directory, else $CAC_GIT_COMMIT (a copy without .git),
    else "unknown"."""
    import subprocess

    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        pass
    return os.environ.get("CAC_GIT_COMMIT") or "unknown"


def device_info() -> dict:
    """The device, software versions, host CPU and XLA settings a timing was taken with."""
    device = jax.devices()[0]
    import jaxlib

    return {"platform": device.platform, "device_kind": device.device_kind,
            "num_devices": jax.device_count(), "num_local_devices": jax.local_device_count(),
            "jax": jax.__version__, "jaxlib": jaxlib.__version__, "python": platform.python_version(),
            "host_cpu": _cpu_model(), "xla_flags": os.environ.get("XLA_FLAGS", ""),
            "compilation_cache_dir": jax.config.jax_compilation_cache_dir,
            "default_matmul_precision": jax.config.jax_default_matmul_precision or "default",
            "git_commit": git_commit()}
