"""The project's dataset names and `load_dataset`, the one entry point callers use.

Project datasets are named '<env>-<kind>' like D4RL's (without D4RL's '-v2'): 3 envs x 5 kinds,
e.g. 'hopper-medium', 'halfcheetah-medium-replay', 'walker2d-medium-expert'. They are generated
by the project (`make dataset ENV=<name>`) into `<cache>/datasets/<name>.hdf5` in D4RL's layout.

Creating missing datasets on demand: the caller passes what makes them,

    load_dataset(name, make_missing=maker)        # maker(name: str, path: pathlib.Path) -> None

(the generator's is `cac_jax.generation.make.make_missing`; the generator sits above agents and
envs in the dependency order, so this leaf package never imports it). The maker must write the
dataset for `name` to `path` (e.g. with `write_d4rl_hdf5`, which is atomic). Without a maker a
missing dataset raises FileNotFoundError telling the user which make target creates it.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional

from cac_jax.data.hdf5_d4rl import load_d4rl_hdf5
from cac_jax.data.identity import check_project_file
from cac_jax.data.minari import load_minari, resolve_minari
from cac_jax.data.names import DATASET_NAMES, ENV_OF_DATASET, env_of
from cac_jax.data.paths import dataset_path
from cac_jax.data.validate import ACTION_TOL
from cac_jax.types import Dataset

DatasetMaker = Callable[[str, Path], None]


def _load_project(name: str, env: str | None, make_missing: Optional[DatasetMaker],
                  action_tol: float | None, accept_foreign: Optional[bool]) -> Dataset:
    path = dataset_path(name)
    if not path.is_file():
        if make_missing is None:
            raise FileNotFoundError(f"dataset {name!r} is not generated yet ({path} does not exist); "
                                    f"run: make dataset ENV={name}")
        make_missing(name, path)
        if not path.is_file():
            raise FileNotFoundError(f"the dataset maker ran for {name!r} but did not create {path}")
    check_project_file(name, path, accept_foreign)
    return load_d4rl_hdf5(path, env=env or env_of(name), action_tol=action_tol)


def load_dataset(name_or_path, env: str | None = None, *,
                 make_missing: Optional[DatasetMaker] = None,
                 action_tol: float | None = ACTION_TOL,
                 accept_foreign: Optional[bool] = None) -> Dataset:
    """Load a dataset by project name, file path, Minari directory or Minari id.

    Dispatch, first match wins:
      1. an existing file ending .hdf5 / .h5   -> `load_d4rl_hdf5` (D4RL layout)
      2. an existing directory                 -> `load_minari`
      3. a project name in DATASET_NAMES       -> `<cache>/datasets/<name>.hdf5` via `load_d4rl_hdf5`;
         if missing, `make_missing(name, path)` creates it when given, else FileNotFoundError
         saying 'run: make dataset ENV=<name>'
      4. a Minari id found under $MINARI_DATASETS_PATH -> `load_minari`
    A path ending .hdf5/.h5 that does not exist, or a name with a '/' (a Minari id) not found
    locally, raises FileNotFoundError; anything else raises ValueError listing the known names.

    env: 'hopper' / 'halfcheetah' / 'walker2d' (or a gym id like 'Hopper-v5'): check obs/act sizes
        against it. Defaults: the env of a project name; a Minari dataset's env_spec; else no check.
    accept_foreign: a project dataset's file must have the content sha256 its card records (checked
        on first use, cached beside the file; see `cac_jax.data.identity`), else DatasetIdentityError
        naming the file, both hashes and the rebuild command. True accepts such a file with a
        warning; None (default) reads the environment variable CAC_ACCEPT_FOREIGN_DATA.
    Returns a numpy `Dataset` (see `cac_jax.data.build`).
    """
    text = str(name_or_path)
    path = Path(text).expanduser()
    if path.suffix in (".hdf5", ".h5"):
        if path.is_file():
            return load_d4rl_hdf5(path, env=env, action_tol=action_tol)
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        return load_minari(path, env=env, action_tol=action_tol)
    if path.is_file():
        raise ValueError(f"{path}: unsupported file type {path.suffix!r}; expected a D4RL-layout "
                         f".hdf5/.h5 file or a Minari dataset directory")
    if text in ENV_OF_DATASET:
        return _load_project(text, env, make_missing, action_tol, accept_foreign)
    try:
        resolve_minari(text)
    except FileNotFoundError:
        if "/" in text:  # shaped like a Minari id ('mujoco/hopper/medium-v0'): say where we looked
            raise
    else:
        return load_minari(text, env=env, action_tol=action_tol)
    raise ValueError(f"unknown dataset {text!r}: not an existing .hdf5/.h5 file, a Minari directory, "
                     f"a local Minari id, or a project dataset. Project datasets: "
                     f"{', '.join(DATASET_NAMES)}")
