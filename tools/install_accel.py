"""Install the CUDA build of jax into this venv when the machine has an NVIDIA GPU.

    .venv/bin/python tools/install_accel.py            # what `make install` runs after the project
    .venv/bin/python tools/install_accel.py --dry-run  # print the pip command, install nothing

A GPU is found by `nvidia-smi -L` (nvidia-smi on PATH) or by the CUDA driver library (libcuda.so.1
in `ldconfig -p`); then `python -m pip install jax[cuda12]==<the installed jax version>` runs with
this interpreter, so jax and jaxlib stay the versions pyproject.toml's pin chose and the CUDA plugin
matches them. CAC_JAX_CPU=1 (any value but empty or 0) keeps the CPU build. Nothing happens when the
plugin of that version is already installed. A failed pip install is reported and does not fail the
install (training then runs on the CPU and says so in its first lines); run this script again to retry.

Exit status: 0 (installed, nothing to do, or pip failed and said so), 2 bad arguments.
"""
from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
from importlib.metadata import PackageNotFoundError, version

from cac_jax.devices import CUDA_EXTRA, cuda_install_command, find_nvidia_gpu


def plan(env=os.environ) -> tuple[list[str] | None, str]:
    """(the pip command to run or None, the line that says why)."""
    if env.get("CAC_JAX_CPU", "").strip() not in ("", "0"):
        return None, f"CAC_JAX_CPU={env['CAC_JAX_CPU']}: keeping the CPU build of jax"
    found = find_nvidia_gpu()
    if found is None:
        return None, ("no NVIDIA GPU (no nvidia-smi listing one on PATH, no libcuda.so.1 in ldconfig -p): "
                      "keeping the CPU build of jax")
    jax_version = version("jax")
    plugin = f"jax-{CUDA_EXTRA}-plugin"
    try:
        if version(plugin) == jax_version:
            return None, f"NVIDIA GPU ({found}); {plugin} {jax_version} is already installed"
    except PackageNotFoundError:
        pass
    command = cuda_install_command(jax_version)
    return command, f"NVIDIA GPU ({found}): installing the CUDA build of jax {jax_version}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dry-run", action="store_true", help="print the pip command instead of running it")
    args = p.parse_args(argv)
    command, why = plan()
    print(f"install_accel: {why}", flush=True)
    if command is None:
        return 0
    if args.dry_run:
        print(f"install_accel: would run: {shlex.join(command)}")
        return 0
    print(f"install_accel: {shlex.join(command)}", flush=True)
    done = subprocess.run(command)
    if done.returncode != 0:
        print(f"install_accel: warning: pip exited {done.returncode}, so jax stays the CPU build and training "
              f"runs on the CPU; to retry: {shlex.join([sys.executable, os.path.abspath(__file__)])}",
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
