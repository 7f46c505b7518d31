"""Writers that are killed or fail midway leave the old file or the new one, never a broken one;
damaged checkpoints are skipped with a reason, never used, never deleted."""
import csv
import glob
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import jax.numpy as jnp
import numpy as np
import pytest

from cac_jax.training.checkpoint import Checkpointer, NoReadableCheckpoint, describe_error
from cac_jax.io import atomic_open, atomic_write_bytes, atomic_write_json, atomic_write_text

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def leftovers(directory):
    return sorted(n for n in os.listdir(directory) if n.endswith(".tmp"))


# --- atomic file writes -----------------------------------------------------------------------

def test_atomic_writers_replace_the_whole_file(tmp_path):
    path = tmp_path / "a.json"
    atomic_write_json(path, {"x": 1})
    atomic_write_json(path, {"x": 2, "y": [1, 2]})
    assert json.loads(path.read_text()) == {"x": 2, "y": [1, 2]}
    atomic_write_text(tmp_path / "t.txt", "hello")
    atomic_write_bytes(tmp_path / "b.bin", b"\x00\x01")
    assert (tmp_path / "t.txt").read_text() == "hello" and (tmp_path / "b.bin").read_bytes() == b"\x00\x01"
    with atomic_open(tmp_path / "s.npz", "wb") as f:
        np.savez(f, mean=np.arange(3.0))
    np.testing.assert_array_equal(np.load(tmp_path / "s.npz")["mean"], np.arange(3.0))
    assert leftovers(tmp_path) == []
    # the usual permissions, not mkstemp's owner-only 0600
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(path).st_mode & 0o777 == 0o666 & ~umask


def test_a_writer_that_raises_midway_leaves_the_old_file(tmp_path):
    path = tmp_path / "summary.json"
    atomic_write_json(path, {"old": True})
    with pytest.raises(RuntimeError, match="disk on fire"):
        with atomic_open(path, "w") as f:
            f.write('{"new": ')
            raise RuntimeError("disk on fire")
    with pytest.raises(TypeError):
        atomic_write_json(path, {"new": object()})  # not serialisable: nothing is written
    assert json.loads(path.read_text()) == {"old": True}
    assert leftovers(tmp_path) == []


WRITER = textwrap.dedent("""
    import sys
    from cac_jax.io import atomic_open, atomic_write_bytes
    path, size, mode = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    if mode == "stall":
        # write half of a new version, say so, then wait to be killed
        with atomic_open(path, "wb") as f:
            f.write(b"N" * (size // 2))
            f.flush()
            print("midway", flush=True)
            sys.stdin.read()
    else:
        version = 0
        while True:  # new versions, each all one byte, as fast as possible
            version = (version + 1) % 26
            atomic_write_bytes(path, bytes([65 + version]) * size)
""")


def start_writer(path, size, mode):
    env = {**os.environ, "PYTHONPATH": ROOT}
    return subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(size), mode], cwd=ROOT, env=env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def test_a_sigkilled_writer_leaves_the_old_or_the_new_file(tmp_path):
    size = 4 << 20
    path = tmp_path / "big.bin"
    atomic_write_bytes(path, b"O" * size)
    # killed in the middle of writing: the old file, whole; the half-written one is a stray .tmp
    proc = start_writer(path, size, "stall")
    assert proc.stdout.readline().strip() == "midway"
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert path.read_bytes() == b"O" * size
    assert len(leftovers(tmp_path)) == 1
    # killed at arbitrary moments while rewriting as fast as it can: always one whole version
    for delay in (0.15, 0.4, 0.7):
        proc = start_writer(path, size, "loop")
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        data = path.read_bytes()
        assert len(data) == size and data == data[:1] * size, "a torn or truncated file"


def test_an_interrupted_csv_log_rewrite_keeps_the_old_log(tmp_path, monkeypatch):
    from experiments import train as cli
    log = cli.CsvLog(str(tmp_path / "metrics.csv"))
    log.append([{"step": s, "seed": 0, "critic_loss": 1.0 / s} for s in (100, 200, 300)])
    before = open(log.path).read()

    real = csv.DictWriter.writerows

    def dies_midway(self, rows):
        rows = list(rows)
        real(self, rows[:1])
        raise KeyboardInterrupt  # e.g. Ctrl-C halfway through the rewrite

    monkeypatch.setattr(csv.DictWriter, "writerows", dies_midway)
    for change in (lambda: log.truncate_after(200), lambda: log.append([{"step": 400, "seed": 0,
                                                                           "critic_loss": 0.0}])):
        with pytest.raises(KeyboardInterrupt):
            change()
        assert open(log.path).read() == before
    monkeypatch.undo()
    log.truncate_after(200)
    assert log.steps() == {100, 200}
    assert leftovers(tmp_path) == []


# --- checkpoints ------------------------------------------------------------------------------

def small_state(v):
    return {"w": jnp.arange(600.0) + v, "b": {"c": jnp.ones((3, 4)) * v, "n": jnp.int32(v)}}


@pytest.fixture
def two_checkpoints(tmp_path):
    directory = str(tmp_path / "checkpoints")
    ckpt = Checkpointer(directory)
    ckpt.save(200, small_state(1))
    ckpt.save(400, small_state(2))
    ckpt.close()
    return directory


def biggest_blob(step_dir):
    return max(glob.glob(os.path.join(step_dir, "default", "ocdbt.process_0", "d", "*")), key=os.path.getsize)


def truncate(path, size=50):
    with open(path, "r+b") as f:
        f.truncate(size)


CORRUPTIONS = {
    "truncated blob": lambda d: truncate(biggest_blob(d)),
    "missing blob": lambda d: os.remove(biggest_blob(d)),
    "missing state directory": lambda d: shutil.rmtree(os.path.join(d, "default")),
    "truncated metadata": lambda d: truncate(os.path.join(d, "default", "_METADATA"), 10),
    "missing manifest": lambda d: os.remove(os.path.join(d, "default", "manifest.ocdbt")),
}


def forget_file_digests(directory, step):
    """The digest record of a step as a save before file digests existed left it (leaves only)."""
    path = os.path.join(directory, "digests", f"{step}.json")
    entry = json.load(open(path))
    del entry["files"]
    json.dump(entry, open(path, "w"))


@pytest.mark.parametrize("files_recorded", [True, False], ids=["file digests", "no file digests"])
@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_an_unreadable_newest_checkpoint_is_skipped_with_a_reason(two_checkpoints, corruption, files_recorded,
                                                                  monkeypatch):
    """With its file digests a damaged step is refused before orbax opens it; without (a step saved
    before they were recorded) orbax's own read fails, quietly."""
    if not files_recorded:
        forget_file_digests(two_checkpoints, 400)
    CORRUPTIONS[corruption](os.path.join(two_checkpoints, "400"))
    noise = []
    monkeypatch.setattr(sys, "unraisablehook", noise.append)
    ckpt = Checkpointer(two_checkpoints)
    step, state, skipped = ckpt.restore_newest(small_state(0))
    ckpt.close()
    assert step == 200
    np.testing.assert_array_equal(np.asarray(state["w"]), np.arange(600.0) + 1)
    assert [s.step for s in skipped] == [400]
    reason = skipped[0].reason
    assert "\n" not in reason and 0 < len(reason) <= 240, reason
    if files_recorded and corruption != "missing state directory":
        assert reason.startswith("DigestMismatch: content digest mismatch:") and "files differ" in reason, reason
    assert noise == []  # orbax's 'Exception ignored in <coroutine>' tracebacks do not leak
    assert os.path.isdir(os.path.join(two_checkpoints, "400"))  # restore_newest moves nothing


def test_set_aside_keeps_the_bad_checkpoint_and_frees_its_step(two_checkpoints):
    truncate(biggest_blob(os.path.join(two_checkpoints, "400")))
    ckpt = Checkpointer(two_checkpoints)
    step, state, skipped = ckpt.restore_newest(small_state(0))
    moved = ckpt.set_aside(400)
    assert moved == os.path.join(two_checkpoints, "400.unreadable") and os.path.isdir(moved)
    assert ckpt.all_steps() == [200]
    ckpt.save(400, small_state(3))  # redone after the fallback: saved, not skipped as "not newer"
    assert ckpt.all_steps() == [200, 400]
    ckpt.save(600, small_state(4))  # retention (keep=2) never touches the set-aside directory
    assert ckpt.all_steps() == [400, 600] and os.path.isdir(moved)
    np.testing.assert_array_equal(np.asarray(ckpt.restore(small_state(0), 400)["w"]), np.arange(600.0) + 3)
    ckpt.close()


def test_when_no_checkpoint_restores_one_error_names_each_step(two_checkpoints):
    for step in ("200", "400"):
        truncate(biggest_blob(os.path.join(two_checkpoints, step)))
    ckpt = Checkpointer(two_checkpoints)
    with pytest.raises(NoReadableCheckpoint) as info:
        ckpt.restore_newest(small_state(0))
    ckpt.close()
    message = str(info.value)
    assert "update 400:" in message and "update 200:" in message and "\n" not in message
    assert [s.step for s in info.value.skipped] == [400, 200]
    assert sorted(os.listdir(two_checkpoints)) == ["200", "400", "digests"]  # nothing moved


def test_describe_error_reads_the_innermost_cause():
    try:
        try:
            raise ValueError("OUT_OF_RANGE: byte range [0, 2298) is not valid for value of size 100")
        except ValueError as inner:
            raise Exception("Encountered error while reading array index\n" + "spec " * 500) from inner
    except Exception as err:
        assert describe_error(err) == ("ValueError: OUT_OF_RANGE: byte range [0, 2298) is not valid for "
                                       "value of size 100")


KILLED_SAVE = textwrap.dedent("""
    import os, signal, sys
    import jax.numpy as jnp
    from orbax.checkpoint._src.path import atomicity
    from cac_jax.training.checkpoint import Checkpointer
    ckpt = Checkpointer(sys.argv[1])
    ckpt.save(200, {"w": jnp.arange(600.0) + 1})

    async def killed(self, *args, **kwargs):  # every array is written; the rename has not happened
        os.kill(os.getpid(), signal.SIGKILL)

    atomicity.AtomicRenameTemporaryPath.finalize = killed
    ckpt.save(400, {"w": jnp.arange(600.0) + 2})
""")


def test_a_checkpoint_save_killed_before_its_rename_leaves_the_previous_one(tmp_path):
    """Orbax writes a step under a temporary name and renames it when complete."""
    directory = str(tmp_path / "checkpoints")
    env = {**os.environ, "PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", KILLED_SAVE, directory], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    names = os.listdir(directory)
    assert "200" in names and "400" not in names
    assert any(n.startswith("400") and "tmp" in n for n in names), names  # the half-finished save
    ckpt = Checkpointer(directory)
    assert ckpt.all_steps() == [200]
    step, state, skipped = ckpt.restore_newest({"w": jnp.zeros(600)})
    assert step == 200 and skipped == []
    np.testing.assert_array_equal(np.asarray(state["w"]), np.arange(600.0) + 1)
    # the killed save had written its digest (before orbax's write); the redo of update 400 replaces it
    ckpt.save(400, {"w": jnp.arange(600.0) + 3})
    np.testing.assert_array_equal(np.asarray(ckpt.restore({"w": jnp.zeros(600)}, 400)["w"]), np.arange(600.0) + 3)
    ckpt.close()
