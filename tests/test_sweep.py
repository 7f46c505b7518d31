"""experiments.sweep end to end on a tiny dataset: one program for a grid, its files, and errors
before compiling."""
import csv
import json
import os

import pytest

from experiments import sweep
from synthetic import random_dataset, write_hdf5

TINY = ["--eval-env", "hopper", "--eval-backend", "gym", "--eval-episodes", "1", "--steps", "100",
        "--log-every", "50", "--calib-every", "25", "--batch-size", "32", "--set", "hidden=(16, 16)",
        "--set", "critic_hidden=(16, 16)", "--set", "num_critics=3"]


@pytest.fixture(scope="module")
def dataset_file(tmp_path_factory):
    return str(write_hdf5(tmp_path_factory.mktemp("data") / "toy.hdf5", random_dataset(num_episodes=30)))


def test_grid_runs_as_one_program_and_writes_every_file(dataset_file, tmp_path):
    rc = sweep.main(["--env", dataset_file, "--algo", "csac-lcb", "--seeds", "2", "--axis", "bc_weight=0,2",
                     "--out", str(tmp_path), "--tag", "g", *TINY])
    assert rc == 0
    out = tmp_path / "g"
    with open(out / "runs.csv") as f:
        runs = list(csv.DictReader(f))
    # grid order: the seed axis rides last
    assert [(float(r["bc_weight"]), int(r["seed"])) for r in runs] == [(0.0, 0), (0.0, 1), (2.0, 0), (2.0, 1)]
    summary = json.loads((out / "summary.json").read_text())
    assert [c["bc_weight"] for c in summary["cells"]] == [0.0, 2.0]
    for cell in summary["cells"]:
        assert cell["ci95_low"] <= cell["score_mean"] <= cell["ci95_high"]
    cov = summary["coverage"]
    assert len(cov["mean_coverage_per_run"]) == 4 and all(0.0 <= c <= 1.0 for c in cov["mean_coverage_per_run"])
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 * 2 and {"q_hat", "sigma_policy", "bc_weight"} <= set(rows[0])


@pytest.mark.parametrize("bad, message", [(["--axis", "bc_weight=0,-1"], "bc_weight"),
                                          (["--axis", "hidden=1,2"], "cannot sweep"),
                                          (["--axis", "miscoverage=abc"], "numbers"),
                                          (["--axis", "alpha=0.1,0.2"], "'miscoverage'")])
def test_bad_grid_is_refused_before_compiling(dataset_file, tmp_path, capsys, bad, message):
    rc = sweep.main(["--env", dataset_file, "--algo", "csac-lcb", "--seeds", "1", "--out", str(tmp_path), *bad, *TINY])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "toy-csac-lcb")
