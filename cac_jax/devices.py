"""Which device JAX trains on, and whether an NVIDIA GPU sits unused beside it.

    from cac_jax.devices import describe_device, warn_if_gpu_unused
    print(describe_device())   # 'device: gpu, 1 x NVIDIA H100 80GB HBM3 (jax 0.10.2)'
    warn_if_gpu_unused()       # one line on stderr when nvidia-smi lists a GPU but JAX sees only the CPU

The GPU is found without JAX: `nvidia-smi -L` (the driver's tool, on PATH) or the CUDA driver
library (libcuda.so.1 in `ldconfig -p`). tools/install_accel.py (run by `make install`) uses the same
checks to install the CUDA build of jax, `cuda_install_command()`, into the venv. Nothing here
imports JAX at import time.
"""
from __future__ import annotations

import os
import shlex
import shutil
import subprocess
import sys
from collections import Counter

CUDA_EXTRA = "cuda12"  # jax's extra that brings the CUDA 12 plugin and its libraries (drivers >= 525)
LDCONFIG_ENV = "CAC_JAX_LDCONFIG"  # the ldconfig to ask (tests put a stand-in here)


def nvidia_gpus(timeout: float = 20.0) -> list[str]:
    """The GPUs `nvidia-smi -L` lists ('GPU 0: NVIDIA H100 80GB HBM3 (UUID: ...)' -> 'NVIDIA H100 80GB
    HBM3'); [] when nvidia-smi is not on PATH, fails (no driver loaded) or lists none."""
    exe = shutil.which("nvidia-smi")
    if exe is None:
        return []
    try:
        done = subprocess.run([exe, "-L"], capture_output=True, text=True, timeout=timeout)
    except (OSError, subprocess.SubprocessError):
        return []
    if done.returncode != 0:
        return []
    names = []
    for line in done.stdout.splitlines():
        if line.startswith("GPU "):
            name = line.split(":", 1)[1] if ":" in line else line
            names.append(name.split("(UUID")[0].strip())
    return names


def _ldconfig() -> str | None:
    if os.environ.get(LDCONFIG_ENV):
        return os.environ[LDCONFIG_ENV]
    return shutil.which("ldconfig") or next((p for p in ("/sbin/ldconfig", "/usr/sbin/ldconfig")
                                             if os.access(p, os.X_OK)), None)


def cuda_driver_library(timeout: float = 20.0) -> str | None:
    """The path of libcuda.so.1 that `ldconfig -p` lists, or None (no ldconfig, or no CUDA driver)."""
    exe = _ldconfig()
    if exe is None:
        return None
    try:
        done = subprocess.run([exe, "-p"], capture_output=True, text=True, timeout=timeout)
    except (OSError, subprocess.SubprocessError):
        return None
    for line in done.stdout.splitlines():
        if line.strip().startswith("libcuda.so.1 "):
            return line.rsplit("=>", 1)[-1].strip()
    return None


def find_nvidia_gpu() -> str | None:
    """How an NVIDIA GPU was found ('nvidia-smi: NVIDIA H100 80GB HBM3', 'libcuda.so.1: /usr/lib/...'),
    or None when neither check finds one."""
    gpus = nvidia_gpus()
    if gpus:
        count = Counter(gpus)
        return "nvidia-smi: " + ", ".join(f"{n} x {name}" if n > 1 else name for name, n in count.items())
    lib = cuda_driver_library()
    return f"libcuda.so.1: {lib}" if lib else None


def cuda_install_command(jax_version: str | None = None, python: str | None = None) -> list[str]:
    """The pip command that installs the CUDA build of the installed jax: jax[cuda12]==<version> (the
    same jax and jaxlib, plus the CUDA plugin and its libraries)."""
    if jax_version is None:
        from importlib.metadata import version
        jax_version = version("jax")
    return [python or sys.executable, "-m", "pip", "install", f"jax[{CUDA_EXTRA}]=={jax_version}"]


def describe_device() -> str:
    """One line: the backend JAX computes on and its devices, e.g. 'device: gpu, 1 x NVIDIA H100 80GB
    HBM3 (jax 0.10.2)' or 'device: cpu, 2 cores (jax 0.10.2)'."""
    import jax
    backend = jax.default_backend()
    devices = jax.devices()
    if backend == "cpu":
        what = f"{os.cpu_count()} cores"
        if len(devices) > 1:
            what = f"{len(devices)} XLA host devices on {what}"
    else:
        what = ", ".join(f"{n} x {kind}" for kind, n in Counter(d.device_kind for d in devices).items())
    return f"device: {backend}, {what} (jax {jax.__version__})"


def _cpu_chosen() -> str | None:
    """The JAX_PLATFORMS setting when it names platforms without a GPU (the user asked for the CPU)."""
    platforms = os.environ.get("JAX_PLATFORMS", "").strip()
    if platforms and not ({"cuda", "gpu", "rocm"} & {p.strip().lower() for p in platforms.split(",")}):
        return platforms
    return None


def gpu_unused_message() -> str | None:
    """The warning for a machine where nvidia-smi lists a GPU but JAX computes on the CPU; None when
    JAX uses an accelerator, when there is no GPU, or when JAX_PLATFORMS asks for the CPU."""
    import jax
    if jax.default_backend() != "cpu" or _cpu_chosen():
        return None
    gpus = nvidia_gpus()
    if not gpus:
        return None
    command = shlex.join(cuda_install_command(jax.__version__))
    return (f"warning: an NVIDIA GPU is here ({gpus[0]}{f' and {len(gpus) - 1} more' if len(gpus) > 1 else ''}) "
            f"but JAX sees only the CPU, so this trains on the CPU (many times slower). JAX's CUDA build is "
            f"missing or does not load; install it with: {command} (what `make install` does when "
            f"CAC_JAX_CPU is unset)")


def warn_if_gpu_unused(file=None) -> str | None:
    """Print gpu_unused_message() (to stderr by default) when there is one; returns it."""
    message = gpu_unused_message()
    if message:
        print(message, file=file or sys.stderr, flush=True)
    return message


def announce_device(file=None) -> str:
    """What a training command prints first: the describe_device() line (stdout), then the warning, if
    any (stderr). Returns the line."""
    line = describe_device()
    print(line, file=file or sys.stdout, flush=True)
    warn_if_gpu_unused()
    return line
