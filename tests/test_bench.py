"""The speed bench's plan and report (issue 34): per-algorithm batches, levers, entry names, lever
ratios against the baseline, the 16-vs-4-seed wall-time target, merging profiles and XLA-flag
variants. No training: plain dicts."""
import json

import pytest

from cac_jax.lab import bench_report
from cac_jax.lab.benchmarks import precision_scope, recommended_batch_size
from experiments import bench


def test_batches_levers_and_entry_names():
    args = bench.parse_args(["--matrix", "--batch", "recommended", "--algo-steps", "rebrac=1000,csac-rebrac=500",
                             "--levers", "unroll=10,precision=bfloat16", "--seeds", "4,16", "--lever-seeds", "4"])
    assert bench.batch_for(args, "rebrac") == 1024 == recommended_batch_size("csac-rebrac")
    assert bench.batch_for(args, "iql") == 256 and bench.batch_for(args, "td3bc") == 256
    assert args.algo_steps == {"rebrac": 1000, "csac-rebrac": 500}
    assert args.levers == [{"unroll": 10}, {"precision": "bfloat16"}] and args.lever_seeds == [4]
    assert bench.entry_name(args, "rebrac", {}) == "rebrac"
    assert bench.entry_name(args, "rebrac", {"unroll": 10}) == "rebrac [unroll=10]"
    args = bench.parse_args(["--batch", "rebrac=512", "--variant", "cmdbuf-off"])
    assert bench.batch_for(args, "rebrac") == 512 and bench.batch_for(args, "iql") == 256
    assert bench.entry_name(args, "rebrac", {"precision": "float32"}) == "rebrac [cmdbuf-off precision=float32]"


@pytest.mark.parametrize("argv", [["--matrix", "--levers", "unroll=0"], ["--matrix", "--levers", "precision=fp8"],
                                  ["--matrix", "--levers", "warp=2"], ["--levers", "unroll=4"],
                                  ["--algo-steps", "rebrac=1234"], ["--batch", "rebrac"]])
def test_bad_plans_are_refused(argv):
    with pytest.raises(SystemExit):
        bench.parse_args(argv)


def test_precision_scope_sets_and_restores():
    import jax
    before = jax.config.jax_default_matmul_precision
    with precision_scope("bfloat16"):
        assert jax.config.jax_default_matmul_precision == "bfloat16"
    assert jax.config.jax_default_matmul_precision == before
    with precision_scope(None):
        assert jax.config.jax_default_matmul_precision == before


def _run(train, flags="", seeds=(4, 16)):
    return {"device": {"platform": "gpu", "device_kind": "H", "num_devices": 1, "jax": "x", "xla_flags": flags},
            "date": "2026-01-01T00:00:00+00:00",
            "settings": {"mode": "full", "seeds": list(seeds), "steps": 1000, "repeats": 3, "rows": 1000},
            "train": train, "compile": {}, "python_loop": {}, "eval": {}, "env_steps": None, "notes": []}


def _m(per_seed, runs):
    return {"updates_per_s_per_seed": per_seed, "updates_per_s_total": per_seed * runs}


def test_levers_scaling_targets_and_merge(tmp_path):
    base = _run({"rebrac": {"4": _m(1000.0, 4), "16": _m(500.0, 16)}, "csac-rebrac": {"4": _m(600.0, 4)},
                 "rebrac [unroll=10]": {"4": _m(1500.0, 4)}, "rebrac [precision=bfloat16]": {"4": {"error": "x"}}})
    other = _run({"rebrac [cmdbuf-off]": {"4": _m(800.0, 4)}}, flags="--xla_gpu_enable_command_buffer=", seeds=(4,))
    prof = {"profiles": [{"algo": "rebrac", "seeds": 4, "unroll": 1, "wall_us_per_update": 900.0,
                          "kernels_per_update": 120.0, "busy_us_per_update": 300.0, "device_busy_fraction": 1 / 3,
                          "top_kernels": []},
                         {"algo": "csac-rebrac", "seeds": 4, "unroll": 1, "error": "boom"}]}
    paths = []
    for name, r in (("base", base), ("prof", prof), ("other", other)):
        paths.append(str(tmp_path / f"{name}.json"))
        with open(paths[-1], "w") as f:
            json.dump(r, f)
    merged = bench_report.merge_results(paths)
    assert set(merged["profile"]) == {"rebrac x4", "csac-rebrac x4"}
    assert merged["xla_flags_by_file"][paths[2]] == "--xla_gpu_enable_command_buffer="
    rows = {(r["entry"], r["seeds"]): r for r in bench_report.lever_rows(merged)}
    assert rows[("rebrac [unroll=10]", 4)]["ratio"] == 1.5
    assert rows[("rebrac [cmdbuf-off]", 4)]["ratio"] == 0.8
    assert rows[("rebrac [precision=bfloat16]", 4)]["ratio"] is None
    targets = {t["target"]: t for t in merged["targets"]}
    assert targets["rebrac updates/s per seed, 4 seeds"]["status"] == "MISS"
    assert targets["rebrac updates/s per seed, 4 seeds"]["value"] == 1000.0
    assert targets["rebrac wall time 16 seeds / 4 seeds"]["value"] == 2.0
    assert targets["rebrac wall time 16 seeds / 4 seeds"]["status"] == "MISS"
    assert targets["iql wall time 16 seeds / 4 seeds"]["status"] == "n/a"
    assert targets["csac updates/s, 1 seed"]["status"] == "n/a"  # csac-rebrac is not csac
    text = bench_report.tables(merged)
    assert "| rebrac [unroll=10] | 4 | 1,500 | 1,000 | 1.50 |" in text
    assert "| rebrac x4 | 900.0 | 120.0 | 300.0 | 600.0 | 33% |" in text
    assert "| csac-rebrac x4 | boom |" in text
