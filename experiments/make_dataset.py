"""Make the project's D4RL-style datasets.

    python -m experiments.make_dataset hopper-medium                 # roll out a committed policy
    python -m experiments.make_dataset hopper-medium --force         # remake it, check it against its card
    python -m experiments.make_dataset hopper-medium --verify        # check the file on disk against its card
    python -m experiments.make_dataset hopper-medium --bench         # rollout speed, nothing written
    python -m experiments.make_dataset --train-behavior hopper       # GPU: train behavior policies,
                                                                     # commit them, write all 5 kinds
Kinds: random, medium, expert (1M transitions rolled out of datasets/policies/<env>-<kind>.msgpack),
medium-expert (medium + expert), medium-replay (every transition the behavior run collected until
the medium snapshot: written by --train-behavior --write-datasets, or rebuilt later by re-running the
recorded behavior run to the medium snapshot, checked against the committed medium policy's hash).

Same bytes everywhere: rollouts use the card's backend (Gymnasium for every committed card, on a GPU
host too) and its seed and stream count; they give the same arrays on any machine and for any
--workers. A committed card records the arrays' content_sha256: a remade file that hashes
differently is reported (exit 2) and the card is left alone unless --update-card. Machine facts
(seconds, host, versions) go to <file stem>.host.json beside the file in $CAC_DATA, not the card.

This module imports JAX only inside functions: rollout worker processes ('spawn') re-import the
main module, and they must start fast and never touch an accelerator.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import platform
import sys
import time

import numpy as np

from cac_jax.data.paths import dataset_path

ENVS = ("hopper", "halfcheetah", "walker2d")  # = cac_jax.data.registry.ENVS, which imports JAX
ENV_OF_DATASET = {f"{env}-{kind}": env for env in ENVS
                  for kind in ("random", "medium", "expert", "medium-replay", "medium-expert")}

ROLLOUT_KINDS = ("random", "medium", "expert")
# Behavior training stops at the first snapshot this good (D4RL-normalised, deterministic eval):
# a margin above the expert levels the datasets must reach (90 hopper/walker2d, 70 halfcheetah).
STOP_AT_NORMALIZED = {"hopper": 96.0, "walker2d": 96.0, "halfcheetah": 80.0}
DEFAULT_STREAMS = {"gym": 32, "mjx": 1000}
REFERENCE_EPISODES = 100
ROLLOUT_METHOD = ("Gymnasium v5 (C MuJoCo); actor in numpy float64 with exact matrix products "
                  "(cac_jax.data.rollout), actions rounded to float32 before MuJoCo; noise numpy PCG64 "
                  "from SeedSequence(seed, spawn_key=(stream,))")


class IdentityMismatch(ValueError):
    """A remade dataset whose content hash is not its committed card's."""


def resolve_backend(backend: str, name: str | None = None) -> str:
    """'card' (default): the backend the committed card of `name` records, else gym. 'auto': mjx on
    a GPU, else gym (other bytes than the cards: only with --update-card or for new datasets)."""
    if backend == "card":
        card = committed_card(name) if name else None
        return (card or {}).get("backend", "gym")
    if backend == "auto":
        import jax
        return "mjx" if jax.default_backend() == "gpu" else "gym"
    return backend


def committed_card(name: str):
    from cac_jax.data import generate
    try:
        return generate.read_card(name)
    except (OSError, ValueError):
        return None


def host_facts(workers=None, **extra) -> dict:
    """Machine-dependent facts for the side file beside a dataset (never in the card)."""
    import gymnasium
    import mujoco
    return {"host": platform.node(), "cpu_count": os.cpu_count(), "workers": workers,
            "machine": platform.machine(), "python": platform.python_version(), "numpy": np.__version__,
            "mujoco": mujoco.__version__, "gymnasium": gymnasium.__version__,
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), **extra}


def reference_returns(env: str, params, hidden, seed: int, workers=None, episodes: int = REFERENCE_EPISODES,
                      show_progress: bool = True) -> dict:
    """The policy's returns over `episodes` fresh episodes (not the dataset's own), stochastic and
    deterministic (tanh of the mean) from the same start states, with standard errors."""
    from cac_jax.data import generate, rollout
    from cac_jax.envs import normalized_score
    spec = generate.actor_spec(params, hidden)
    out = {"episodes": episodes, "seed": seed,
           "note": "fresh episodes, each seeded by SeedSequence(seed, spawn_key=(2**31, episode))"}
    for deterministic in (False, True):
        res = rollout.reference_episodes(env, spec, episodes, seed, deterministic, workers, show_progress)
        out["deterministic" if deterministic else "stochastic"] = rollout.summarize_returns(
            res["returns"], res["lengths"], deterministic, lambda r: normalized_score(env, r))
    return out


def rollout_kind(env: str, kind: str, transitions: int, num_streams: int, seed: int, backend: str,
                 workers=None, show_progress: bool = True, reference_episodes: int = REFERENCE_EPISODES):
    """(arrays, recipe, stream ends, seconds) of the rollout dataset <env>-<kind>."""
    from cac_jax.data import generate
    params, digest, info = generate.load_policy(env, kind)
    hidden = tuple(info.get("hidden", (256, 256)))
    start = time.time()
    if backend == "mjx":
        policy = generate.behavior_policy_fn(env, hidden)
        arrays = generate.rollout_mjx(env, policy, params, transitions, num_streams, seed)
        method = "MJX (cac_jax.envs), JAX policy: deterministic for a seed on one machine only"
    else:
        arrays = generate.rollout_gym(env, params, transitions, num_streams, seed, workers, hidden, show_progress)
        method = ROLLOUT_METHOD
    seconds = {"rollout": round(time.time() - start, 1)}
    start = time.time()
    refs = reference_returns(env, params, hidden, seed, workers, reference_episodes, show_progress)
    seconds["reference_returns"] = round(time.time() - start, 1)
    behavior = info.get("behavior_config") or {}
    recipe = {"recipe": f"rollout of the {kind} behavior policy, actions sampled from the stochastic policy",
              "seed": seed, "backend": backend, "num_streams": num_streams,
              "stream_length": transitions // num_streams, "rollout_method": method,
              "policy_sha256": digest, "policy_env_steps": info.get("env_steps"),
              "policy_eval_return": {
                  "return_mean": info.get("eval_return"), "actions": "deterministic (tanh of the mean)",
                  "episodes": behavior.get("eval_episodes"),
                  "source": f"the behavior run's own evaluation of this snapshot ({info.get('train_backend', 'gym')})"},
              "reference_return": refs}
    return arrays, recipe, generate.stream_ends(transitions, num_streams), seconds


def read_arrays(path) -> dict:
    """The arrays of a D4RL-layout file in the generator's naming (qpos/qvel at top level)."""
    import h5py
    with h5py.File(path, "r") as f:
        out = {k: f[k][()] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
        out["qpos"], out["qvel"] = f["infos/qpos"][()], f["infos/qvel"][()]
    return out


def _check_against_card(name: str, card: dict, committed, path, update_card: bool) -> str:
    """Write the card when allowed; return a one-line verdict, or raise IdentityMismatch."""
    from cac_jax.data import generate, identity
    old = (committed or {}).get("content_sha256")
    if old == card["content_sha256"]:
        return f"{name}: content sha256 {old} matches the committed card"
    if old is None or update_card:
        generate.write_card_file(card)
        return (f"{name}: content sha256 {card['content_sha256']}; card written to {identity.card_path(name)}"
                + (f" (was {old})" if old else ""))
    raise IdentityMismatch(f"{path}: the remade {name} hashes to content sha256 {card['content_sha256']}, but its "
                           f"card {identity.card_path(name)} records {old}: this machine made other bytes. The card "
                           f"is left as it is and the loader will refuse this file. Compare the recipe (seed, "
                           f"num_streams, backend, policy_sha256) and <file>.host.json with the card's machine; pass "
                           f"--update-card to make this the new reference.")


def make_named(name: str, path=None, transitions: int = 1_000_000, num_streams: int = None, seed: int = None,
               backend: str = "card", workers: int = None, update_card: bool = False,
               show_progress: bool = True, reference_episodes: int = REFERENCE_EPISODES) -> dict:
    """Write dataset `name` (e.g. hopper-medium) into the cache and return its card. By default the
    recipe (backend, streams, seed) is the committed card's; a committed content hash must match
    (else IdentityMismatch) unless update_card, which rewrites the card."""
    from cac_jax.data import generate
    from cac_jax.data.identity import file_content_sha256
    if name not in ENV_OF_DATASET:
        raise ValueError(f"unknown dataset {name!r}; known: {', '.join(ENV_OF_DATASET)}")
    env, kind = ENV_OF_DATASET[name], name[len(ENV_OF_DATASET[name]) + 1:]
    committed = committed_card(name)
    backend = resolve_backend(backend, name)
    if kind == "medium-replay":  # the behavior run's own buffer, rebuilt by re-running that run
        return rebuild_medium_replay(env, path)
    recipe_of = committed if committed and committed.get("backend", "gym") == backend else {}
    num_streams = num_streams or recipe_of.get("num_streams") or DEFAULT_STREAMS[backend]
    seed = recipe_of.get("seed", 0) if seed is None else seed
    path = path or dataset_path(name)
    if kind in ROLLOUT_KINDS:
        arrays, recipe, ends, seconds = rollout_kind(env, kind, transitions, num_streams, seed, backend, workers,
                                                      show_progress, reference_episodes)
    elif kind == "medium-expert":
        # D4RL's recipe: the medium and expert datasets, concatenated (made first if missing).
        start = time.time()
        parts, ends, recipe_parts, offset = [], [], [], 0
        for part in ("medium", "expert"):
            part_path = dataset_path(f"{env}-{part}")
            if not part_path.exists():
                make_named(f"{env}-{part}", transitions=transitions, num_streams=num_streams, seed=seed,
                           backend=backend, workers=workers, update_card=update_card, show_progress=show_progress,
                           reference_episodes=reference_episodes)
            part_card = generate.read_card(f"{env}-{part}")
            digest = file_content_sha256(part_path)
            if part_card.get("content_sha256") not in (None, digest):
                raise IdentityMismatch(f"{part_path}: content sha256 {digest} is not its card's "
                                       f"{part_card['content_sha256']}; remake it first: make dataset "
                                       f"ENV={env}-{part} ARGS=--force")
            parts.append(read_arrays(part_path))
            n = parts[-1]["rewards"].shape[0]
            ends.append(generate.stream_ends(n, part_card.get("num_streams", 1), offset))
            offset += n
            recipe_parts.append({"name": f"{env}-{part}", "content_sha256": digest,
                                 "num_streams": part_card.get("num_streams")})
        arrays = generate.concat_arrays(*parts)
        ends = np.concatenate(ends)
        recipe = {"recipe": "medium + expert, concatenated", "parts": recipe_parts}
        seconds = {"concatenate": round(time.time() - start, 1)}
    else:
        raise ValueError(f"unknown dataset kind {kind!r}")
    card = generate.write_dataset(name, arrays, recipe, path, ends_of_streams=ends, write_card=False,
                                  host=host_facts(workers or os.cpu_count(), seconds=seconds,
                                                  command=" ".join(sys.argv)))
    print(_check_against_card(name, card, committed, path, update_card), flush=True)
    return card


def verify(name: str) -> int:
    """Check the file on disk against the committed card; 0 when it matches, else 2."""
    from cac_jax.data import identity
    path = dataset_path(name)
    expected = identity.card_content_sha256(name)
    if not path.exists():
        print(f"error: {path} does not exist; make it with `make dataset ENV={name}`", file=sys.stderr)
        return 2
    if expected is None:
        print(f"error: {identity.card_path(name)} records no content_sha256 to check against", file=sys.stderr)
        return 2
    actual = identity.file_content_sha256(path)
    if actual != expected:
        print(f"error: {path}: {identity.mismatch_problem(name, actual, expected)}", file=sys.stderr)
        return 2
    print(f"{path}: content sha256 {actual} matches {identity.card_path(name)}")
    return 0


def bench(name: str, transitions: int, workers=None) -> int:
    """Roll out `transitions` of dataset `name`'s recipe (nothing written); print the rate."""
    from cac_jax.data import generate
    env, kind = ENV_OF_DATASET[name], name[len(ENV_OF_DATASET[name]) + 1:]
    if kind not in ROLLOUT_KINDS:
        raise ValueError(f"--bench rolls out a policy: name a random, medium or expert dataset, not {name}")
    params, _, info = generate.load_policy(env, kind)
    streams = (committed_card(name) or {}).get("num_streams", DEFAULT_STREAMS["gym"])
    transitions -= transitions % streams
    start = time.time()
    generate.rollout_gym(env, params, transitions, streams, 0, workers, tuple(info.get("hidden", (256, 256))))
    seconds = time.time() - start
    workers = min(workers or os.cpu_count(), streams)
    print(f"bench {name}: {transitions} transitions, {streams} streams, {workers} worker process(es) on "
          f"{os.cpu_count()} cpu(s): {seconds:.1f} s including process start-up, {transitions / seconds:,.0f} "
          f"transitions/s, about {1e6 / (transitions / seconds):.0f} s per 1M")
    return 0


def rebuild_medium_replay(env: str, path=None, update_card: bool = False) -> dict:
    """Write <env>-medium-replay by re-running the committed behavior run (its config and seed, from
    the medium policy's side-car) until the medium snapshot, and check the re-run reached the very
    same medium parameters (sha256) before trusting its buffer."""
    import jax

    from cac_jax.data import generate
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
                               "medium policy's sha256)", update_card=update_card,
                               seconds={"behavior_rerun": round(time.time() - start, 1)}, policy_sha256=medium_sha)


def behavior_trainer(backend: str):
    """generate.train_behavior (MJX) or generate.train_behavior_gym (Gymnasium)."""
    from cac_jax.data import generate
    return generate.train_behavior if backend == "mjx" else generate.train_behavior_gym


def write_medium_replay(run, until: int, backend: str, path=None, note: str = "", update_card: bool = False,
                        seconds=None, **recipe_extra) -> dict:
    """<env>-medium-replay from a behavior run's buffer: every transition until `until` env steps,
    env stream by env stream (each stream's cut-off last episode is a fragment on the card)."""
    from cac_jax.data import generate
    cfg = run.config
    name = f"{cfg.env}-medium-replay"
    committed = committed_card(name)
    replay = generate.replay_until(run.buffer, until, cfg.num_envs)
    n = replay["rewards"].shape[0]
    path = path or dataset_path(name)
    card = generate.write_dataset(name, replay, {
        "recipe": "every transition of the behavior run until the medium snapshot" + note, "seed": cfg.seed,
        "behavior_config": dataclasses.asdict(cfg), "until_env_steps": until, "backend": backend,
        "num_streams": cfg.num_envs, **recipe_extra}, path, ends_of_streams=generate.stream_ends(n, cfg.num_envs),
        write_card=False, host=host_facts(seconds=seconds, command=" ".join(sys.argv)))
    print(_check_against_card(name, card, committed, path, update_card), flush=True)
    return card


def train_behavior(args) -> None:
    """Train, pick levels, commit policies + a learning curve, write all five datasets.

    Snapshots are written to $CAC_DATA/behavior/<env>/ as they are made; the chosen levels are
    committed under datasets/policies/ before anything slower (reference returns) runs. New
    policies make new datasets, so their cards are rewritten; rollouts use Gymnasium (the same
    bytes on every machine) unless --backend mjx.
    """
    import jax

    from cac_jax.data import generate
    from cac_jax.envs import REF_SCORES
    stop_at = args.stop_at_return
    if stop_at is None and args.train_behavior in STOP_AT_NORMALIZED:
        low, high = REF_SCORES[args.train_behavior]
        stop_at = low + STOP_AT_NORMALIZED[args.train_behavior] / 100.0 * (high - low)
    cfg = generate.BehaviorConfig(env=args.train_behavior, num_envs=args.num_envs, env_steps=args.env_steps,
                                  updates_per_step=args.updates_per_step, snapshot_every=args.snapshot_every,
                                  start_steps=args.start_steps, seed=args.seed or 0,
                                  max_seconds=args.max_seconds, stop_at_return=stop_at).validate()
    backend = resolve_backend("auto" if args.backend == "card" else args.backend)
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
    for level, i in zip(ROLLOUT_KINDS, idx):
        refs = reference_returns(env, run.snapshots[i][1], cfg.hidden, 0, args.workers,
                                 episodes=args.reference_episodes)
        stochastic = refs["stochastic"]
        print(f"  {level}: stochastic return {stochastic['return_mean']:.1f} +- {stochastic['return_se']:.1f} "
              f"(normalized {stochastic['normalized_mean']:.1f}, {refs['episodes']} episodes)")
        steps, params, ret = run.snapshots[i]
        generate.save_policy(generate.policy_path(env, level), params,
                             {**info_common, "level": level, "env_steps": steps, "eval_return": ret,
                              "reference_return": refs})
    if args.write_datasets:
        medium_steps = run.snapshots[idx[1]][0]
        if run.buffer is None:  # --from-snapshots: the buffer is gone, re-run to the medium snapshot
            card = rebuild_medium_replay(env, update_card=True)
        else:
            card = write_medium_replay(run, medium_steps, backend, update_card=True)
        print(f"{env}-medium-replay: {card['transitions']} transitions, normalized {card['normalized_mean']:.1f}")
        rollout_backend = "mjx" if args.backend == "mjx" else "gym"
        for kind in ("random", "medium", "expert", "medium-expert"):
            card = make_named(f"{env}-{kind}", transitions=args.transitions, backend=rollout_backend,
                              workers=args.workers, update_card=True)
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
    p.add_argument("--reference-episodes", type=int, default=REFERENCE_EPISODES,
                   help="fresh episodes per reference return of a behavior policy")
    p.add_argument("--from-snapshots", action="store_true",
                   help="with --train-behavior: do not train; pick the levels from the snapshots an earlier run of "
                        "the same config and seed left in $CAC_DATA/behavior/ENV, cut by this config's stop rule")
    p.add_argument("--write-datasets", action="store_true", help="with --train-behavior: write all five datasets")
    p.add_argument("--transitions", type=int, default=1_000_000)
    p.add_argument("--streams", type=int, default=None,
                   help=f"rollout streams (default: the card's, else {DEFAULT_STREAMS['gym']} gym / "
                        f"{DEFAULT_STREAMS['mjx']} mjx); part of the recipe, so it changes the bytes")
    p.add_argument("--workers", type=int, default=None,
                   help="rollout processes (default os.cpu_count()); does not change the bytes")
    p.add_argument("--backend", default="card", choices=("card", "gym", "mjx", "auto"),
                   help="rollouts: 'card' = the committed card's backend (gym for every card; the default); "
                        "behavior training: card/auto = mjx on a GPU, else gym")
    p.add_argument("--seed", type=int, default=None, help="rollout seed (default: the card's, else 0)")
    p.add_argument("--force", action="store_true", help="remake an existing dataset (checked against its card)")
    p.add_argument("--update-card", action="store_true",
                   help="write the card even where a committed card records another content hash")
    p.add_argument("--verify", action="store_true",
                   help="check the existing file against its card's content hash (exit 2 if it differs)")
    p.add_argument("--bench", action="store_true",
                   help="time a rollout of --transitions (default here 96,000) of NAME's recipe; nothing written")
    args = p.parse_args(argv)
    try:
        if args.train_behavior:
            train_behavior(args)
            return 0
        if not args.name:
            p.error("name a dataset or pass --train-behavior ENV")
        if args.name not in ENV_OF_DATASET:
            raise ValueError(f"unknown dataset {args.name!r}; known: {', '.join(ENV_OF_DATASET)}")
        if args.bench:
            return bench(args.name, args.transitions if args.transitions != 1_000_000 else 96_000, args.workers)
        if args.verify and dataset_path(args.name).exists() and not args.force:
            return verify(args.name)
        if dataset_path(args.name).exists() and not args.force:
            print(f"{dataset_path(args.name)} exists (pass --force to remake it, --verify to check it)")
            return 0
        card = make_named(args.name, transitions=args.transitions, num_streams=args.streams, seed=args.seed,
                          backend=args.backend, workers=args.workers, update_card=args.update_card)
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
               "from the committed behavior policy (1M transitions; a few minutes on a 2-core CPU)")
        print(f"{name} is not in the cache: generating {path} {how}", flush=True)
        make_named(name, path)
    from cac_jax.data.registry import set_dataset_maker
    set_dataset_maker(maker)


if __name__ == "__main__":
    sys.exit(main())
