"""Make the project's D4RL-style datasets.

    python -m experiments.make_dataset hopper-medium                 # roll out a committed policy
    python -m experiments.make_dataset --train-behavior hopper       # GPU: train behavior policies,
                                                                     # commit them, write all 5 kinds
Kinds: random, medium, expert (1M transitions rolled out of datasets/policies/<env>-<kind>.msgpack),
medium-expert (medium + expert), medium-replay (every transition the behavior run collected until
the medium snapshot: written by --train-behavior --write-datasets, or rebuilt later by re-running the
recorded behavior run to the medium snapshot, checked against the committed medium policy's hash).
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import sys
import time

import jax
import numpy as np

from cac_jax.data import generate
from cac_jax.data.paths import dataset_path
from cac_jax.data.registry import ENV_OF_DATASET, set_dataset_maker

ROLLOUT_KINDS = ("random", "medium", "expert")
# Behavior training stops at the first snapshot this good (D4RL-normalised, deterministic eval):
# a margin above the expert levels the datasets must reach (90 hopper/walker2d, 70 halfcheetah).
STOP_AT_NORMALIZED = {"hopper": 96.0, "walker2d": 96.0, "halfcheetah": 80.0}


def resolve_backend(backend: str) -> str:
    if backend == "auto":
        return "mjx" if jax.default_backend() == "gpu" else "gym"
    return backend


def rollout_kind(env: str, kind: str, transitions: int, num_envs: int, seed: int, backend: str) -> dict:
    params, digest, info = generate.load_policy(env, kind)
    policy = generate.behavior_policy_fn(env, tuple(info.get("hidden", (256, 256))))
    fn = generate.rollout_mjx if backend == "mjx" else generate.rollout_gym
    start = time.time()
    arrays = fn(env, policy, params, transitions, num_envs, seed)
    recipe = {"recipe": f"rollout of the {kind} behavior policy, actions sampled from the stochastic policy",
              "seed": seed, "backend": backend, "num_streams": num_envs, "policy_sha256": digest,
              "policy_env_steps": info.get("env_steps"), "policy_eval_return": info.get("eval_return"),
              "reference_returns": info.get("reference_returns"), "seconds": round(time.time() - start, 1)}
    return arrays, recipe


def read_arrays(path) -> dict:
    """The arrays of a D4RL-layout file in the generator's naming (qpos/qvel at top level)."""
    import h5py
    with h5py.File(path, "r") as f:
        out = {k: f[k][()] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
        out["qpos"], out["qvel"] = f["infos/qpos"][()], f["infos/qvel"][()]
    return out


def make_named(name: str, path=None, transitions: int = 1_000_000, num_envs: int = None, seed: int = 0,
               backend: str = "auto") -> dict:
    """Write dataset `name` (e.g. hopper-medium) into the cache; return its card."""
    if name not in ENV_OF_DATASET:
        raise ValueError(f"unknown dataset {name!r}; known: {', '.join(ENV_OF_DATASET)}")
    env, kind = ENV_OF_DATASET[name], name[len(ENV_OF_DATASET[name]) + 1:]
    backend = resolve_backend(backend)
    num_envs = num_envs or (1000 if backend == "mjx" else 10)
    if kind in ROLLOUT_KINDS:
        arrays, recipe = rollout_kind(env, kind, transitions, num_envs, seed, backend)
    elif kind == "medium-expert":
        # D4RL's recipe: the medium and expert datasets, concatenated (made first if missing).
        parts = []
        for part in ("medium", "expert"):
            part_path = dataset_path(f"{env}-{part}")
            if not part_path.exists():
                make_named(f"{env}-{part}", transitions=transitions, num_envs=num_envs, seed=seed, backend=backend)
            parts.append(read_arrays(part_path))
        arrays = generate.concat_arrays(*parts)
        recipe = {"recipe": "medium + expert, concatenated",
                  "parts": [generate.read_card(f"{env}-{p}") for p in ("medium", "expert")]}
    else:  # medium-replay: the behavior run's own buffer, rebuilt by re-running that run
        return rebuild_medium_replay(env, path)
    return generate.write_dataset(name, arrays, recipe, path)


def rebuild_medium_replay(env: str, path=None) -> dict:
    """Write <env>-medium-replay by re-running the committed behavior run (its config and seed, from
    the medium policy's side-car) until the medium snapshot, and check the re-run reached the very
    same medium parameters (sha256) before trusting its buffer."""
    _, medium_sha, info = generate.load_policy(env, "medium")
    cfg_fields = info.get("behavior_config")
    if not cfg_fields or info.get("env_steps") is None:
        raise FileNotFoundError(f"{generate.policy_path(env, 'medium')} records no behavior run to replay")
    backend = info.get("train_backend", "gym")
    if backend == "mjx" and jax.default_backend() != "gpu":
        print(f"warning: the {env} behavior run was made in MJX; re-running it without a GPU is very slow",
              file=sys.stderr)
    until = int(info["env_steps"])
    cfg_fields = {**cfg_fields, "hidden": tuple(cfg_fields["hidden"]), "env_steps": until,
                  "max_seconds": None, "stop_at_return": None}
    cfg = generate.BehaviorConfig(**cfg_fields).validate()
    print(f"{env}-medium-replay: re-running the {backend} behavior run (seed {cfg.seed}) to {until} env steps",
          flush=True)
    start = time.time()
    run = behavior_trainer(backend)(cfg, out_dir=None)
    final_sha = generate.params_sha256(run.snapshots[-1][1])
    if final_sha != medium_sha:
        raise ValueError(f"{env}: the re-run ended with actor parameters {final_sha[:12]}, not the committed "
                         f"medium policy's {medium_sha[:12]}: the run did not repeat (other device or versions?)")
    return write_medium_replay(run, until, backend, path, note=" (re-run; its final actor matched the committed "
                               "medium policy's sha256)", policy_sha256=medium_sha,
                               seconds=round(time.time() - start, 1))


def behavior_trainer(backend: str):
    """generate.train_behavior (MJX) or generate.train_behavior_gym (Gymnasium)."""
    return generate.train_behavior if backend == "mjx" else generate.train_behavior_gym


def write_medium_replay(run, until: int, backend: str, path=None, note: str = "", **recipe_extra) -> dict:
    """<env>-medium-replay from a behavior run's buffer: every transition until `until` env steps."""
    cfg = run.config
    replay = generate.replay_until(run.buffer, until, cfg.num_envs)
    return generate.write_dataset(f"{cfg.env}-medium-replay", replay, {
        "recipe": "every transition of the behavior run until the medium snapshot" + note, "seed": cfg.seed,
        "behavior_config": dataclasses.asdict(cfg), "until_env_steps": until, "backend": backend,
        **recipe_extra}, path)


def train_behavior(args) -> None:
    """Train, pick levels, commit policies + a learning curve, write all five datasets.

    Snapshots are written to $CAC_DATA/behavior/<env>/ as they are made; the chosen levels are
    committed under datasets/policies/ before anything slower (reference returns) runs.
    """
    from cac_jax.envs import REF_SCORES
    stop_at = args.stop_at_return
    if stop_at is None and args.train_behavior in STOP_AT_NORMALIZED:
        low, high = REF_SCORES[args.train_behavior]
        stop_at = low + STOP_AT_NORMALIZED[args.train_behavior] / 100.0 * (high - low)
    cfg = generate.BehaviorConfig(env=args.train_behavior, num_envs=args.num_envs, env_steps=args.env_steps,
                                  updates_per_step=args.updates_per_step, snapshot_every=args.snapshot_every,
                                  start_steps=args.start_steps, seed=args.seed,
                                  max_seconds=args.max_seconds, stop_at_return=stop_at).validate()
    backend = resolve_backend(args.backend)
    out_dir = os.path.join(str(dataset_path("x").parent.parent), "behavior", cfg.env)
    if args.from_snapshots:
        # No training: the run this config describes, read back from the snapshots a (longer or
        # killed) run of the same seed wrote, cut where this config's stop rule fires.
        run = generate.load_snapshot_run(cfg, out_dir)
        print(f"{cfg.env}: {len(run.snapshots) - 1} snapshots read from {out_dir}, up to {run.snapshots[-1][0]} env steps")
    else:
        run = behavior_trainer(backend)(cfg, out_dir=out_dir)
    idx = generate.choose_levels(run)
    env = cfg.env
    info_common = {"env": env, "hidden": list(cfg.hidden), "behavior_config": dataclasses.asdict(cfg),
                   "train_seconds": round(run.seconds, 1), "train_backend": backend,
                   "levels_from_snapshots": bool(args.from_snapshots),
                   "device": jax.devices()[0].device_kind}
    for level, i in zip(ROLLOUT_KINDS, idx):
        steps, params, ret = run.snapshots[i]
        generate.save_policy(generate.policy_path(env, level), params,
                             {**info_common, "level": level, "env_steps": steps, "eval_return": ret})
    os.makedirs(generate.POLICIES_DIR, exist_ok=True)
    with open(os.path.join(generate.POLICIES_DIR, f"{env}-learning-curve.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env_steps", "eval_return_deterministic"])
        for steps, _, ret in run.snapshots:
            w.writerow([steps, "" if ret is None else f"{ret:.2f}"])
    print(f"{env}: levels (snapshot index) {dict(zip(ROLLOUT_KINDS, idx))}, trained {run.seconds:.0f}s on {backend}")
    from cac_jax.evaluate import evaluate
    policy = generate.behavior_policy_fn(env, cfg.hidden)
    ref_backend = backend if args.reference_backend == "auto" else args.reference_backend
    episodes = 100 if ref_backend == "mjx" else args.reference_episodes
    refs = {}
    for level, i in zip(ROLLOUT_KINDS, idx):
        res = evaluate(policy, run.snapshots[i][1], env, episodes, jax.random.PRNGKey(123), backend=ref_backend,
                       deterministic=False)
        refs[level] = {"return_mean": float(res.mean_return), "return_std": float(res.std_return),
                       "normalized": float(res.normalized_mean), "episodes": episodes, "stochastic": True}
        print(f"  {level}: stochastic return {res.mean_return:.1f} (normalized {res.normalized_mean:.1f})")
    for level, i in zip(ROLLOUT_KINDS, idx):
        steps, params, ret = run.snapshots[i]
        generate.save_policy(generate.policy_path(env, level), params,
                             {**info_common, "level": level, "env_steps": steps, "eval_return": ret,
                              "reference_returns": refs})
    if args.write_datasets:
        medium_steps = run.snapshots[idx[1]][0]
        if run.buffer is None:  # --from-snapshots: the buffer is gone, re-run to the medium snapshot
            card = rebuild_medium_replay(env)
        else:
            card = write_medium_replay(run, medium_steps, backend)
        print(f"{env}-medium-replay: {card['transitions']} transitions, normalized {card['normalized_mean']:.1f}")
        for kind in ("random", "medium", "expert", "medium-expert"):
            card = make_named(f"{env}-{kind}", transitions=args.transitions, backend=backend)
            print(f"{env}-{kind}: {card['transitions']} transitions, {card['episodes']} episodes, "
                  f"normalized {card['normalized_mean']:.1f}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("name", nargs="?", help="dataset to make, e.g. hopper-medium")
    p.add_argument("--train-behavior", metavar="ENV", help="train behavior policies for ENV (GPU)")
    p.add_argument("--env-steps", type=int, default=1_000_000)
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--updates-per-step", type=int, default=16)
    p.add_argument("--snapshot-every", type=int, default=20_000)
    p.add_argument("--start-steps", type=int, default=20_000)
    p.add_argument("--max-seconds", type=float, default=None, help="stop behavior training after this long")
    p.add_argument("--stop-at-return", type=float, default=None, help="stop once a snapshot evaluates this high (default: STOP_AT_NORMALIZED)")
    p.add_argument("--reference-episodes", type=int, default=20, help="episodes per reference return (gym)")
    p.add_argument("--reference-backend", default="auto", choices=("auto", "mjx", "gym"),
                   help="simulator of the reference returns (default: the training backend; gym skips an MJX compile)")
    p.add_argument("--from-snapshots", action="store_true",
                   help="with --train-behavior: do not train; pick the levels from the snapshots an earlier run of "
                        "the same config and seed left in $CAC_DATA/behavior/ENV, cut by this config's stop rule")
    p.add_argument("--write-datasets", action="store_true", help="with --train-behavior: write all five datasets")
    p.add_argument("--transitions", type=int, default=1_000_000)
    p.add_argument("--streams", type=int, default=None, help="parallel rollout streams (default 1000 mjx / 10 gym)")
    p.add_argument("--backend", default="auto", choices=("auto", "mjx", "gym"),
                   help="mjx (GPU) or gym (C MuJoCo, CPU) for behavior training and rollouts")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--force", action="store_true", help="overwrite an existing dataset")
    args = p.parse_args(argv)
    try:
        if args.train_behavior:
            train_behavior(args)
            return 0
        if not args.name:
            p.error("name a dataset or pass --train-behavior ENV")
        if dataset_path(args.name).exists() and not args.force:
            print(f"{dataset_path(args.name)} exists (pass --force to remake it)")
            return 0
        card = make_named(args.name, transitions=args.transitions, num_envs=args.streams, seed=args.seed,
                          backend=args.backend)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(json.dumps(card, indent=1))
    return 0


def install_maker():
    """Let `load_dataset` make a missing project dataset on demand (used by experiments.train)."""
    def maker(name, path):
        how = ("re-running the behavior run to its medium snapshot (tens of minutes on a CPU)"
               if name.endswith("medium-replay") else
               "from the committed behavior policy (1M transitions; about 3 minutes on a CPU)")
        print(f"{name} is not in the cache: generating {path} {how}", flush=True)
        make_named(name, path)
    set_dataset_maker(maker)


if __name__ == "__main__":
    sys.exit(main())
