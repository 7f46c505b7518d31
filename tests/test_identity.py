"""Content identity of datasets: the canonical hash, its cache, and the loader's check against cards."""
from __future__ import annotations

import json
import os

import h5py
import numpy as np
import pytest

from cac_jax.data import identity, load_dataset, write_d4rl_hdf5
from cac_jax.data.identity import DatasetIdentityError, content_sha256, file_content_sha256
from cac_jax.data.paths import dataset_path


def arrays(n=12, seed=0, with_infos=True):
    rng = np.random.default_rng(seed)
    out = {"observations": rng.normal(size=(n, 11)).astype(np.float32),
           "actions": rng.uniform(-1, 1, size=(n, 3)).astype(np.float32),
           "rewards": rng.normal(size=n).astype(np.float32),
           "next_observations": rng.normal(size=(n, 11)).astype(np.float32),
           "terminals": np.zeros(n, bool), "timeouts": np.zeros(n, bool)}
    out["terminals"][n // 2] = True
    out["timeouts"][-1] = True
    if with_infos:
        out["infos/qpos"] = rng.normal(size=(n, 6)).astype(np.float32)
        out["infos/qvel"] = rng.normal(size=(n, 6)).astype(np.float32)
    return out


def test_content_hash_is_canonical():
    a = arrays()
    digest = content_sha256(a)
    assert digest == content_sha256(dict(reversed(list(a.items()))))  # key order does not matter
    nested = {k: v for k, v in a.items() if not k.startswith("infos/")}
    nested["infos"] = {"qpos": a["infos/qpos"], "qvel": a["infos/qvel"]}
    assert content_sha256(nested) == digest
    assert content_sha256({**a, "extra": np.ones(3)}) == digest  # only the D4RL arrays count
    big_endian = {**a, "rewards": a["rewards"].astype(">f4")}
    assert content_sha256(big_endian) == digest  # bytes are hashed little-endian
    changed = {**a, "rewards": a["rewards"].copy()}
    changed["rewards"][3] = np.nextafter(changed["rewards"][3], np.float32(np.inf))
    assert content_sha256(changed) != digest  # one ulp of one value
    assert content_sha256({**a, "rewards": a["rewards"].astype(np.float64)}) != digest  # dtype counts
    assert content_sha256({**a, "actions": a["actions"].reshape(6, 6)}) != digest  # shape counts


def test_file_hash_matches_arrays_and_is_cached(tmp_path):
    a = arrays()
    plain = write_d4rl_hdf5(tmp_path / "a.hdf5", a, {"note": "one"})
    packed = write_d4rl_hdf5(tmp_path / "b.hdf5", a, {"note": "other"}, compression="gzip")
    assert file_content_sha256(plain) == file_content_sha256(packed) == content_sha256(a)
    cache = tmp_path / "a.hdf5.sha256"
    entry = json.loads(cache.read_text())
    assert entry["content_sha256"] == content_sha256(a) and entry["size"] == os.path.getsize(plain)
    # a matching cache entry is trusted (so the file is not read again)...
    cache.write_text(json.dumps({**entry, "content_sha256": "f" * 64}))
    assert file_content_sha256(plain) == "f" * 64
    # ...until the file changes (size or mtime)
    st = os.stat(plain)
    os.utime(plain, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    assert file_content_sha256(plain) == content_sha256(a)


def test_minari_directory_hash(tmp_path):
    data = tmp_path / "m" / "data"
    data.mkdir(parents=True)
    with h5py.File(data / "main_data.hdf5", "w") as f:
        for i in range(2):
            f.create_dataset(f"episode_{i}/rewards", data=np.arange(3, dtype=np.float32) + i)
    (data / "metadata.json").write_text("{}")
    digest = file_content_sha256(tmp_path / "m")
    assert len(digest) == 64 and digest == file_content_sha256(data)
    with h5py.File(data / "main_data.hdf5", "r+") as f:
        f["episode_1/rewards"][0] = 7.0
    os.utime(data / "main_data.hdf5", ns=(1, 1))  # make sure the cache entry no longer matches
    assert file_content_sha256(tmp_path / "m") != digest


@pytest.fixture
def project(tmp_path, monkeypatch):
    """A cache with hopper-medium written from `arrays()` and a card recording its hash."""
    monkeypatch.setenv("CAC_DATA", str(tmp_path / "cache"))
    monkeypatch.delenv(identity.ACCEPT_FOREIGN_ENV, raising=False)
    monkeypatch.setattr(identity, "CARDS_DIR", str(tmp_path / "cards"))
    (tmp_path / "cards").mkdir()
    a = arrays()
    (tmp_path / "cards" / "hopper-medium.json").write_text(json.dumps({"content_sha256": content_sha256(a)}))
    write_d4rl_hdf5(dataset_path("hopper-medium"), a)
    return a


def _refusal(path, expected, actual):
    with pytest.raises(DatasetIdentityError) as err:
        load_dataset("hopper-medium")
    text = str(err.value)
    assert text.startswith(str(path)) and expected in text and actual in text
    assert "make dataset ENV=hopper-medium" in text and "accept_foreign=True" in text
    assert identity.ACCEPT_FOREIGN_ENV in text
    return text


def test_matching_file_loads(project):
    assert load_dataset("hopper-medium").size == 12
    assert (dataset_path("hopper-medium").parent / "hopper-medium.hdf5.sha256").exists()


def test_foreign_file_is_refused_and_the_opt_out_accepts_it(project, monkeypatch):
    path = dataset_path("hopper-medium")
    foreign = arrays(seed=1)
    write_d4rl_hdf5(path, foreign)
    _refusal(path, content_sha256(project), content_sha256(foreign))
    with pytest.warns(UserWarning, match="accepted although"):
        assert load_dataset("hopper-medium", accept_foreign=True).size == 12
    monkeypatch.setenv(identity.ACCEPT_FOREIGN_ENV, "1")
    with pytest.warns(UserWarning):
        assert load_dataset("hopper-medium").size == 12
    with pytest.raises(DatasetIdentityError):  # an explicit False wins over the environment
        load_dataset("hopper-medium", accept_foreign=False)


def test_corrupted_file_is_refused(project):
    path = dataset_path("hopper-medium")
    load_dataset("hopper-medium")  # checked once and cached...
    with h5py.File(path, "r+") as f:  # ...then one stored value changes in place
        f["observations"][5, 2] = 123.0
    os.utime(path, ns=(1, 1))
    corrupted = {**project, "observations": project["observations"].copy()}
    corrupted["observations"][5, 2] = 123.0
    _refusal(path, content_sha256(project), content_sha256(corrupted))


def test_no_hash_on_the_card_means_no_check(project, tmp_path):
    (tmp_path / "cards" / "hopper-medium.json").write_text(json.dumps({"name": "hopper-medium"}))
    write_d4rl_hdf5(dataset_path("hopper-medium"), arrays(seed=2))
    assert load_dataset("hopper-medium").size == 12


def test_training_run_records_its_data_and_resume_refuses_other_data(tmp_path):
    """config.json records the dataset's content hash and size; a resume on a file at the same path
    with other arrays is refused (the driver checks this before compiling anything)."""
    from experiments import train

    path = tmp_path / "mine.hdf5"
    write_d4rl_hdf5(path, arrays())
    record = identity.dataset_record(str(path), 12)
    assert record == {"source": str(path), "content_sha256": content_sha256(arrays()), "transitions": 12}
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps({"dataset": record}))
    train.check_resume_config(str(run_dir), {"dataset": identity.dataset_record(str(path), 12)})  # same data
    write_d4rl_hdf5(path, arrays(seed=5))
    with pytest.raises(ValueError, match="not the one this run was trained on") as err:
        train.check_resume_config(str(run_dir), {"dataset": identity.dataset_record(str(path), 12)})
    assert record["content_sha256"] in str(err.value) and content_sha256(arrays(seed=5)) in str(err.value)
    # runs recorded before config.json held a dataset hash are not blocked by this check
    identity.check_same_dataset(None, identity.dataset_record(str(path)), "old/config.json")
