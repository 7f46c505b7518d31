"""Where datasets live on disk.

The project never writes generated data into the git tree: everything goes under a cache directory,
`$CAC_DATA` if set, else `~/.cache/cac_jax`. Minari datasets are read (never downloaded) from
`$MINARI_DATASETS_PATH`, else `~/.minari/datasets`, which is Minari's own default.
"""
from __future__ import annotations

import os
from pathlib import Path


def cac_data_dir() -> Path:
    """The project's cache root: `$CAC_DATA` or `~/.cache/cac_jax` (read at call time, not import)."""
    root = os.environ.get("CAC_DATA")
    return Path(root).expanduser() if root else Path.home() / ".cache" / "cac_jax"


def datasets_dir() -> Path:
    """`<cache>/datasets`, the folder of the project's generated D4RL-layout files."""
    return cac_data_dir() / "datasets"


def dataset_path(name: str) -> Path:
    """`<cache>/datasets/<name>.hdf5`: where the project dataset `name` (e.g. 'hopper-medium') lives."""
    return datasets_dir() / f"{name}.hdf5"


def minari_datasets_dir() -> Path:
    """Minari's local root: `$MINARI_DATASETS_PATH` or `~/.minari/datasets`."""
    root = os.environ.get("MINARI_DATASETS_PATH")
    return Path(root).expanduser() if root else Path.home() / ".minari" / "datasets"
