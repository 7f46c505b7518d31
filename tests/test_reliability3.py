"""Reliability, round 3 (issue 35): every checkpoint of a run corrupt, a full disk, two makers of one
dataset, a policy file edited after it was written. Each is refused in one line, nothing is lost and
nothing half-written is left; orbax's and tensorstore's reader tasks print nothing."""
import glob
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from synthetic import random_dataset, write_hdf5
from test_reliability2 import COMMON, fake_programs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NOISE = ("Traceback", "Task exception", "never retrieved", "Event loop is closed", "Exception ignored",
         "Task was destroyed", "meta_path")


def child_env(**extra):
    return {**os.environ, "PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu", **extra}


def run_python(args, timeout=300, **kwargs):
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=child_env(), capture_output=True, text=True,
                          timeout=timeout, **kwargs)


def snapshot(directory):
    """{relative path: bytes} of every file under `directory` (directories as None)."""
    out = {}
    for root, dirs, files in os.walk(directory):
        for name in dirs:
            out[os.path.relpath(os.path.join(root, name), directory)] = None
        for name in files:
            path = os.path.join(root, name)
            with open(path, "rb") as f:
                out[os.path.relpath(path, directory)] = f.read()
    return out


@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory):
    return str(write_hdf5(tmp_path_factory.mktemp("data") / "toy.hdf5", random_dataset(num_episodes=30)))


# --- 1: every checkpoint corrupt ------------------------------------------------------------------

def test_resume_with_every_checkpoint_garbled_refuses_in_one_line_and_changes_nothing(
        dataset_file, tmp_path, monkeypatch):
    """A real `python -m experiments.train --resume` (a child process: what orbax's reader tasks print
    from their threads or at exit reaches its stderr). Update 400 has its file digests, so it is refused
    before orbax opens it; update 200's record of its files is removed (a step saved before they were
    recorded), so orbax reads the garbled bytes and fails or restores values the leaf digest refuses."""
    from experiments import train as cli
    run_dir = str(tmp_path / "run")
    fake_programs(monkeypatch)
    assert cli.main(["--env", dataset_file, "--run-dir", run_dir, *COMMON]) == 0
    checkpoints = os.path.join(run_dir, "checkpoints")
    record = os.path.join(checkpoints, "digests", "200.json")
    entry = json.load(open(record))
    del entry["files"]
    json.dump(entry, open(record, "w"))
    rng = np.random.default_rng(0)
    for path in glob.glob(os.path.join(checkpoints, "*", "default", "ocdbt.process_0", "d", "*")):
        size = os.path.getsize(path)  # every byte of every array file
        with open(path, "wb") as f:
            f.write(rng.integers(0, 256, size, dtype=np.uint8).tobytes())
    before = snapshot(run_dir)
    proc = run_python(["-m", "experiments.train", "--env", dataset_file, "--run-dir", run_dir, *COMMON, "--resume"])
    text = proc.stdout + proc.stderr
    assert proc.returncode == 2, text
    assert not any(n in text for n in NOISE), text
    errors = [ln for ln in text.splitlines() if "update 400" in ln or "update 200" in ln]
    assert len(errors) == 1 and errors[0].startswith("error: no checkpoint under"), text
    assert "update 400: DigestMismatch: content digest mismatch" in errors[0] and "files differ" in errors[0]
    assert "update 200: " in errors[0]
    after = snapshot(run_dir)
    # the lock file's holder line names the process that held it last; nothing else changes
    assert {k: v for k, v in after.items() if k != ".lock"} == {k: v for k, v in before.items() if k != ".lock"}


READ_FAILS_MIDWAY = textwrap.dedent("""
    import glob, json, os, sys, threading, time
    import jax.numpy as jnp, numpy as np
    import tensorstore as ts
    from orbax.checkpoint._src.serialization import serialization
    from cac_jax.training.checkpoint import Checkpointer, NoReadableCheckpoint
    directory = sys.argv[1]
    ckpt = Checkpointer(directory)
    rng = np.random.default_rng(0)
    state = lambda: {f"w{i}": jnp.asarray(rng.normal(size=500).astype(np.float32)) for i in range(8)}
    ckpt.save(200, state())
    ckpt.save(400, state())
    for step in (200, 400):  # no record of the files (saved before it existed): orbax reads them
        entry = json.load(open(ckpt.digest_path(step)))
        del entry["files"]
        json.dump(entry, open(ckpt.digest_path(step), "w"))
        blobs = glob.glob(os.path.join(directory, str(step), "default", "ocdbt.process_0", "d", "*"))
        os.truncate(max(blobs, key=os.path.getsize), 50)
    read_shard = serialization._read_shard

    async def slow_after_success(*args, **kwargs):
        out = await read_shard(*args, **kwargs)  # the truncated file's read fails here, at once
        promise, future = ts.Promise.new()
        threading.Timer(0.5, promise.set_result, (None,)).start()
        await future  # the other reads are still in tensorstore's hands when the first one fails
        return out

    serialization._read_shard = slow_after_success
    try:
        ckpt.restore_newest(state())
    except NoReadableCheckpoint as err:
        print("refused:", err, flush=True)
    time.sleep(1.5)  # any callback still pending fires before the interpreter exits
""")


def test_a_read_failing_while_others_are_in_flight_prints_nothing(tmp_path):
    """Orbax's event loop closes as soon as one read fails; reads still in flight then call into a
    closed loop from tensorstore's threads ('RuntimeError: Event loop is closed', printed) and their
    tasks are destroyed pending (asyncio logs them). Here every other read is held in flight on
    purpose for 0.5 s: the loop waits for them before closing, so nothing is printed."""
    proc = run_python(["-c", READ_FAILS_MIDWAY, str(tmp_path / "checkpoints")])
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("refused: no checkpoint under") and "update 400: " in proc.stdout
    assert not any(n in proc.stdout + proc.stderr for n in NOISE), proc.stdout + proc.stderr
