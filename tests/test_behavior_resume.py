"""A behavior run stopped midway and resumed from its checkpoint ends exactly where an uninterrupted one does."""
import dataclasses
import os

import jax
import numpy as np
import pytest

from cac_jax.generation import behavior, checkpoint

# hopper: its episodes terminate at random times, so the checkpoint at 200 env steps falls in the
# middle of episodes and the resumed envs must continue MuJoCo's state (and later reset from
# the envs' own RNG) exactly.
CFG = behavior.BehaviorConfig(env="hopper", num_envs=2, env_steps=400, start_steps=100, updates_per_step=1,
                              batch_size=32, snapshot_every=100, eval_episodes=1, hidden=(16, 16))


class Killed(Exception):
    pass


def _curve(out):
    with open(os.path.join(out, "curve.csv")) as f:
        return [line.split(",")[:2] for line in f]  # steps, return (not the wall seconds)


def test_resumed_gym_run_equals_the_uninterrupted_one(tmp_path, monkeypatch):
    full_dir, cut_dir = str(tmp_path / "full"), str(tmp_path / "cut")
    full = behavior.train_behavior_gym(CFG, out_dir=full_dir, progress=False)

    # Kill the run while it checkpoints at 300 env steps: the 300-step snapshot is already in its
    # curve, the checkpoint is not, so the resume starts from the 200-step checkpoint.
    real_save = checkpoint.save

    def save_then_die(out_dir, env_steps, *args, **kw):
        if env_steps == 300:
            raise Killed
        real_save(out_dir, env_steps, *args, **kw)

    monkeypatch.setattr(checkpoint, "save", save_then_die)
    with pytest.raises(Killed):
        behavior.train_behavior_gym(CFG, out_dir=cut_dir, progress=False)
    monkeypatch.setattr(checkpoint, "save", real_save)
    assert checkpoint.latest(cut_dir)["env_steps"] == 200
    assert _curve(cut_dir)[-1][0] == "300"

    # The resumed run must not be fooled by the stale 300 row, nor by any other state.
    resumed = behavior.train_behavior_gym(CFG, out_dir=cut_dir, progress=False, resume=True)
    assert [s for s, _, _ in resumed.snapshots] == [0, 100, 200, 300, 400]
    for (_, p, r), (_, q, s) in zip(full.snapshots, resumed.snapshots):
        assert r == s
        jax.tree.map(np.testing.assert_array_equal, p, q)
    for name in behavior.Buffer._fields:  # the transitions collected after the resume too
        np.testing.assert_array_equal(getattr(full.buffer, name), getattr(resumed.buffer, name), err_msg=name)
    assert _curve(cut_dir) == _curve(full_dir)
    # the final checkpoints hold the same agent (critics, targets, Adam moments, temperature)
    a, b = checkpoint.load(full_dir), checkpoint.load(cut_dir)
    assert a[1].keys() == b[1].keys() and any(k.startswith("agent/") for k in a[1])
    for k in a[1]:
        np.testing.assert_array_equal(a[1][k], b[1][k], err_msg=k)
    for k in a[2]:
        np.testing.assert_array_equal(a[2][k], b[2][k], err_msg=k)


def test_resume_refuses_another_recipe_and_a_missing_checkpoint(tmp_path):
    out = str(tmp_path / "run")
    short = dataclasses.replace(CFG, env_steps=200)
    behavior.train_behavior_gym(short, out_dir=out, progress=False)
    with pytest.raises(ValueError, match="batch_size: saved 32, asked 64"):
        behavior.train_behavior_gym(dataclasses.replace(short, batch_size=64), out_dir=out, progress=False,
                                    resume=True)
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        behavior.train_behavior_gym(short, out_dir=str(tmp_path / "none"), progress=False, resume=True)


MJX_TEST = "test_resumed_mjx_run_equals_the_uninterrupted_one"
IN_GPU_CHILD = "CAC_TEST_MJX_GPU_CHILD"  # set in the child process that runs the MJX test on the GPU


def gpu_unavailable() -> str | None:
    """Why JAX would not find a GPU on this host (None if it does). The suite pins this process to
    the CPU (conftest.py sets JAX_PLATFORMS=cpu), so the GPU is looked for the way a child process
    would see it: an NVIDIA device node first (no child on a machine without one), then a JAX probe
    with JAX_PLATFORMS left to JAX's own choice."""
    import glob
    import subprocess
    import sys
    import shutil
    if not (glob.glob("/dev/nvidia[0-9]*") or glob.glob("/proc/driver/nvidia/gpus/*") or shutil.which("nvidia-smi")):
        return "no NVIDIA GPU on this host (no /dev/nvidia<N>, /proc/driver/nvidia/gpus or nvidia-smi)"
    env = {k: v for k, v in os.environ.items() if k != "JAX_PLATFORMS"}
    probe = subprocess.run([sys.executable, "-c", "import jax; print(jax.default_backend())"], env=env,
                           capture_output=True, text=True, timeout=300)
    backend = probe.stdout.strip().splitlines()[-1] if probe.stdout.strip() else f"nothing ({probe.stderr[-200:]})"
    return None if backend == "gpu" else f"an NVIDIA device is there but JAX's default backend is {backend} (jax[cuda] missing?)"


def test_resumed_mjx_run_equals_the_uninterrupted_one(tmp_path, monkeypatch):
    """MJX behavior runs compile for ~40 min on the 2-core CPU (checked there by hand, 2026-12-18); a
    GPU does it in a few minutes. Under the suite this process runs on the CPU even on a GPU host, so
    where a GPU exists the test runs itself again in a child process that JAX puts on the GPU, and the
    skip says which of the two is missing otherwise."""
    if jax.default_backend() != "gpu":
        if os.environ.get(IN_GPU_CHILD):
            pytest.fail(f"the child process meant to run on the GPU got JAX backend {jax.default_backend()}")
        why = gpu_unavailable()
        if why is not None:
            pytest.skip(f"needs a GPU (an MJX behavior run compiles for ~40 min on a CPU): {why}")
        import subprocess
        import sys
        env = {**{k: v for k, v in os.environ.items() if k not in ("JAX_PLATFORMS", "XLA_FLAGS")},
               "JAX_PLATFORMS": "cuda", IN_GPU_CHILD: "1"}  # the child's conftest.py sets its XLA_FLAGS
        child = subprocess.run([sys.executable, "-m", "pytest", f"{__file__}::{MJX_TEST}", "-n", "0", "-q",
                                "-p", "no:cacheprovider", "--basetemp", str(tmp_path / "child")],
                               cwd=os.path.dirname(os.path.dirname(__file__)), env=env, capture_output=True,
                               text=True, timeout=3600)
        assert child.returncode == 0 and " passed" in child.stdout, child.stdout[-4000:] + child.stderr[-2000:]
        return
    cfg = behavior.BehaviorConfig(env="hopper", num_envs=2, env_steps=80, start_steps=20, updates_per_step=1,
                                  batch_size=8, snapshot_every=20, eval_episodes=1, hidden=(8, 8))
    full = behavior.train_behavior(cfg, out_dir=str(tmp_path / "full"), progress=False)
    real_save = checkpoint.save

    def save_then_die(out_dir, env_steps, *args, **kw):
        if env_steps == 60:
            raise Killed
        real_save(out_dir, env_steps, *args, **kw)

    monkeypatch.setattr(checkpoint, "save", save_then_die)
    with pytest.raises(Killed):
        behavior.train_behavior(cfg, out_dir=str(tmp_path / "cut"), progress=False)
    monkeypatch.setattr(checkpoint, "save", real_save)
    resumed = behavior.train_behavior(cfg, out_dir=str(tmp_path / "cut"), progress=False, resume=True)
    assert [s for s, _, _ in resumed.snapshots] == [0, 20, 40, 60, 80]
    for (_, p, r), (_, q, s) in zip(full.snapshots, resumed.snapshots):
        assert r == s
        jax.tree.map(np.testing.assert_array_equal, p, q)
    for name in behavior.Buffer._fields:
        np.testing.assert_array_equal(getattr(full.buffer, name), getattr(resumed.buffer, name), err_msg=name)
    a, b = checkpoint.load(str(tmp_path / "full")), checkpoint.load(str(tmp_path / "cut"))
    for k in a[1]:  # agent and the MJX env states
        np.testing.assert_array_equal(a[1][k], b[1][k], err_msg=k)
