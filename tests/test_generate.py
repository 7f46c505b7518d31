"""The dataset generator: deterministic rollouts of committed policies, level choice, medium-replay."""
import numpy as np
import pytest

from cac_jax.data import generate, load_dataset


@pytest.fixture(scope="module")
def medium():
    params, digest, info = generate.load_policy("hopper", "medium")
    return params, generate.behavior_policy_fn("hopper", tuple(info["hidden"]))


def test_committed_policy_hash_matches_its_card(medium):
    _, digest, info = generate.load_policy("hopper", "medium")
    assert digest == info["sha256"]


def test_gym_rollout_is_deterministic_for_a_seed(medium, tmp_path, monkeypatch):
    params, policy = medium
    a = generate.rollout_gym("hopper", policy, params, 120, 4, seed=3)
    b = generate.rollout_gym("hopper", policy, params, 120, 4, seed=3)
    c = generate.rollout_gym("hopper", policy, params, 120, 4, seed=4)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["actions"], c["actions"])
    assert a["observations"].shape == (120, 11) and a["qpos"].shape == (120, 6)
    # each stream of 30 steps ends with a timeout unless it terminated there
    ends = np.arange(29, 120, 30)
    assert np.all(a["timeouts"][ends] | a["terminals"][ends])
    assert not np.any(a["timeouts"] & a["terminals"])
    # within a stream, next_observations[t] is observations[t+1] unless an episode ended at t
    cut = a["terminals"] | a["timeouts"]
    same = ~cut[:-1] & (np.arange(119) % 30 != 29)
    np.testing.assert_array_equal(a["next_observations"][:-1][same], a["observations"][1:][same])
    # the written file loads through the normal loader with its card in metadata/
    monkeypatch.setattr(generate, "CARDS_DIR", str(tmp_path / "cards"))
    card = generate.write_dataset("hopper-medium", a, {"recipe": "test"}, path=tmp_path / "h.hdf5")
    ds = load_dataset(str(tmp_path / "h.hdf5"), env="hopper")
    assert ds.size == 120 and card["transitions"] == 120
    assert card["episodes"] == int(np.max(np.asarray(ds.episode_ids))) + 1
    np.testing.assert_allclose(card["return_mean"], generate.episode_returns(a).mean())


def test_choose_levels_and_replay_until():
    snaps = [(0, None, None), (10, None, 100.0), (20, None, 310.0), (30, None, 500.0), (40, None, 900.0)]
    run = generate.BehaviorRun(snaps, None, None, 0.0)
    assert generate.choose_levels(run) == (0, 2, 4)  # 310 is nearest 900 / 3
    t, e = 5, 2
    buf = generate.Buffer(*(np.zeros((t, e) + s, dt) for s, dt in
                            [((3,), np.float32), ((1,), np.float32), ((), np.float32), ((3,), np.float32),
                             ((), bool), ((), bool), ((2,), np.float32), ((2,), np.float32)]))
    buf = buf._replace(rewards=np.arange(t * e, dtype=np.float32).reshape(t, e))
    out = generate.replay_until(buf, env_steps=6, num_envs=e)  # 3 vector steps
    np.testing.assert_array_equal(out["rewards"], [0, 2, 4, 1, 3, 5])  # env stream by env stream
    np.testing.assert_array_equal(out["timeouts"], [False, False, True, False, False, True])


def test_medium_replay_rebuild_repeats_the_run_and_checks_the_medium_hash(tmp_path, monkeypatch):
    """A tiny Gymnasium behavior run; medium = its 200-step snapshot. Re-running the recorded config
    must give back exactly that run's first 200 steps, and a medium policy that the re-run does not
    reproduce must be refused."""
    import dataclasses

    from experiments import make_dataset

    monkeypatch.setattr(generate, "POLICIES_DIR", str(tmp_path / "policies"))
    monkeypatch.setattr(generate, "CARDS_DIR", str(tmp_path / "cards"))
    cfg = generate.BehaviorConfig(env="hopper", num_envs=2, env_steps=400, start_steps=100, updates_per_step=1,
                                  batch_size=32, snapshot_every=100, eval_episodes=1, hidden=(16, 16))
    run = generate.train_behavior_gym(cfg, out_dir=None, progress=False)
    info = {"hidden": [16, 16], "behavior_config": dataclasses.asdict(cfg), "train_backend": "gym"}
    steps, params, _ = run.snapshots[2]
    assert steps == 200
    generate.save_policy(generate.policy_path("hopper", "medium"), params, {**info, "env_steps": steps})
    card = make_dataset.rebuild_medium_replay("hopper", path=tmp_path / "mr.hdf5")
    got = make_dataset.read_arrays(tmp_path / "mr.hdf5")
    want = generate.replay_until(run.buffer, 200, cfg.num_envs)
    assert card["transitions"] == 200
    for k in ("observations", "actions", "rewards", "terminals", "timeouts"):
        np.testing.assert_array_equal(got[k], want[k])
    # the 300-step parameters claimed as the 200-step medium: the re-run cannot reproduce them
    generate.save_policy(generate.policy_path("hopper", "medium"), run.snapshots[3][1], {**info, "env_steps": 200})
    with pytest.raises(ValueError, match="did not repeat"):
        make_dataset.rebuild_medium_replay("hopper", path=tmp_path / "bad.hdf5")


def test_snapshot_run_is_cut_where_the_stop_rule_fires(tmp_path):
    """Read back from a snapshot directory (with an older run appended before it), the run stops at
    the first snapshot the config's stop rule accepts, as the training loop would have."""
    import dataclasses

    out = str(tmp_path)
    generate.save_snapshot(out, 0, {"w": np.zeros(2)}, None, 0.0)
    generate.save_snapshot(out, 10, {"w": np.full(2, -1.0)}, 999.0, 1.0)  # an older run, overwritten below
    curve = [(0, None, 0.0), (10, 100.0, 5.0), (20, 250.0, 11.0), (30, 420.0, 16.0), (40, 380.0, 22.0), (50, 500.0, 27.0)]
    for steps, ret, sec in curve:
        generate.save_snapshot(out, steps, {"w": np.full(2, float(steps))}, ret, sec)
    cfg = generate.BehaviorConfig(env="hopper", num_envs=2, env_steps=50, start_steps=10, snapshot_every=10)
    run = generate.load_snapshot_run(dataclasses.replace(cfg, stop_at_return=400.0), out)
    assert [s for s, _, _ in run.snapshots] == [0, 10, 20, 30] and run.seconds == 16.0
    np.testing.assert_array_equal(run.snapshots[-1][1]["w"], [30.0, 30.0])
    assert run.buffer is None
    run = generate.load_snapshot_run(dataclasses.replace(cfg, max_seconds=20.0), out)
    assert run.snapshots[-1][0] == 40  # the first snapshot taken after 20 s
    assert generate.load_snapshot_run(cfg, out).snapshots[-1][0] == 50
    with pytest.raises(FileNotFoundError, match="curve.csv"):
        generate.load_snapshot_run(cfg, str(tmp_path / "none"))
