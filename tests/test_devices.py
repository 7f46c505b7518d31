"""The accelerator: `make install`'s tools/install_accel.py installs jax's CUDA build when an NVIDIA GPU
is found (stand-in nvidia-smi / ldconfig on PATH, --dry-run) and nothing otherwise; training commands
name their device and warn when a GPU sits beside a CPU-only JAX."""
import os
import stat
import subprocess
import sys
from importlib.metadata import version

import jax
import pytest

from cac_jax import devices

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "tools", "install_accel.py")
GPU_LINE = "GPU 0: NVIDIA H100 80GB HBM3 (UUID: GPU-00000000-0000-0000-0000-000000000000)"


def stand_in(folder, name, stdout, rc=0):
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / name
    path.write_text(f"#!/bin/sh\ncat <<'EOF'\n{stdout}\nEOF\nexit {rc}\n")
    path.chmod(path.stat().st_mode | stat.S_IEXEC)
    return str(path)


def machine(tmp_path, nvidia_smi=None, ldconfig="", **extra):
    """An environment whose PATH holds only a stand-in nvidia-smi (when given) before the system's
    folders, and whose ldconfig is a stand-in listing `ldconfig`."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(parents=True, exist_ok=True)
    if nvidia_smi is not None:
        stand_in(bin_dir, "nvidia-smi", *nvidia_smi)
    env = {k: v for k, v in os.environ.items() if k not in ("CAC_JAX_CPU",)}
    # the system folders without any real nvidia-smi (this test also passes on a GPU host)
    system = [d for d in os.defpath.split(os.pathsep) + ["/usr/bin", "/bin"]
              if d and not os.path.exists(os.path.join(d, "nvidia-smi"))]
    env["PATH"] = os.pathsep.join([str(bin_dir), *dict.fromkeys(system)])
    env[devices.LDCONFIG_ENV] = stand_in(tmp_path / "ld", "ldconfig", ldconfig)
    env.update(extra)
    return env


def install_accel(env, *args):
    done = subprocess.run([sys.executable, SCRIPT, *args], cwd=ROOT, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_a_stand_in_nvidia_smi_makes_install_accel_install_the_matching_cuda_jax(tmp_path):
    out = install_accel(machine(tmp_path, nvidia_smi=(GPU_LINE,)), "--dry-run")
    want = f"{sys.executable} -m pip install 'jax[cuda12]=={version('jax')}'"
    assert f"would run: {want}" in out, out
    assert "NVIDIA H100 80GB HBM3" in out


def test_the_cuda_driver_library_alone_is_a_gpu_too(tmp_path):
    listing = "\tlibcuda.so.1 (libc6,x86-64) => /usr/lib/x86_64-linux-gnu/libcuda.so.1"
    out = install_accel(machine(tmp_path, ldconfig=listing), "--dry-run")
    assert "libcuda.so.1: /usr/lib/x86_64-linux-gnu/libcuda.so.1" in out and "would run:" in out


@pytest.mark.parametrize("case", ["no gpu", "nvidia-smi without a driver", "CAC_JAX_CPU=1"])
def test_without_a_gpu_or_with_cac_jax_cpu_nothing_is_installed(tmp_path, case):
    env = {"no gpu": lambda: machine(tmp_path),
           "nvidia-smi without a driver": lambda: machine(tmp_path, nvidia_smi=(
               "NVIDIA-SMI has failed because it couldn't communicate with the NVIDIA driver.", 9)),
           "CAC_JAX_CPU=1": lambda: machine(tmp_path, nvidia_smi=(GPU_LINE,), CAC_JAX_CPU="1")}[case]()
    out = install_accel(env, "--dry-run")
    assert "keeping the CPU build of jax" in out and "would run" not in out and "pip" not in out, out
    assert out.count("\n") == 1


def test_the_makefile_install_step_runs_install_accel():
    makefile = open(os.path.join(ROOT, "Makefile")).read()
    rule = makefile[makefile.index("$(STAMP): pyproject.toml"):makefile.index("install: $(STAMP)")]
    assert "$(PY) tools/install_accel.py" in rule
    assert rule.index('pip install -q -e ".[dev]"') < rule.index("tools/install_accel.py") < rule.index("touch")


def test_the_device_line_names_jaxs_backend_and_devices():
    line = devices.describe_device()
    assert line.startswith(f"device: {jax.default_backend()}, ") and f"(jax {jax.__version__})" in line
    if jax.default_backend() == "cpu":
        assert f"{os.cpu_count()} cores" in line


def test_a_gpu_beside_a_cpu_only_jax_is_warned_about(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PATH", machine(tmp_path, nvidia_smi=(GPU_LINE,))["PATH"])
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    monkeypatch.delenv("JAX_PLATFORMS", raising=False)
    message = devices.warn_if_gpu_unused()
    assert message and message.startswith("warning: an NVIDIA GPU is here (NVIDIA H100 80GB HBM3)")
    assert f"jax[cuda12]=={jax.__version__}" in message
    assert capsys.readouterr().err.strip() == message
    # JAX_PLATFORMS=cpu is the user's choice: no warning; no nvidia-smi: none either
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    assert devices.warn_if_gpu_unused() is None
    monkeypatch.delenv("JAX_PLATFORMS")
    monkeypatch.setenv("PATH", machine(tmp_path / "none")["PATH"])
    assert devices.warn_if_gpu_unused() is None
    assert capsys.readouterr().err == ""


def test_train_prints_its_device_first(tmp_path, capsys):
    from experiments import train
    assert train.main(["--env", str(tmp_path / "missing.hdf5"), "--run-dir", str(tmp_path / "run")]) == 2
    out = capsys.readouterr().out.splitlines()
    assert out and out[0] == devices.describe_device()
