"""The domain of every numeric config field and command-line number, declared once, checked before
anything is built or written.

    check_domain("--eval-episodes", 0, "positive int")
    # ValueError: --eval-episodes must be a positive integer, got 0
    check_fields(CSACConfig(critic_lr=-1.0))
    # ValueError: CSACConfig field 'critic_lr' must be a positive finite number, got -1.0

`FIELD_DOMAINS` maps a config field *name* to its domain, shared by every agent config and
`TrainConfig`: a name means one thing across the project (docs/design.md, "Each alpha has its own
name"), so `critic_lr` has one domain wherever it appears. `check_fields(config)` checks every field
of a config dataclass that has one; each config's `validate()` calls it before its own cross-field
checks. tests/test_reliability2.py fails if a numeric field of any preset has no domain here.

Values that are not concrete (a traced grid value inside a vmap) are skipped: they cannot be read
without a device round trip, and `cac_jax.training.sharding.check_grid` checks a grid's concrete rows
before tracing.
"""
from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple, Optional

import numpy as np


class Domain(NamedTuple):
    """A set of allowed values. kind: 'int', 'float' or 'layers' (a tuple of layer widths).
    low / high: bounds (None: unbounded), *_open: whether the bound itself is excluded.
    optional: None is allowed. words: how the domain reads after 'must'."""
    kind: str
    words: str
    low: Optional[float] = None
    high: Optional[float] = None
    low_open: bool = False
    high_open: bool = False
    optional: bool = False

    def or_none(self) -> "Domain":
        return self._replace(optional=True, words=f"{self.words} or None")

    def contains(self, value) -> bool:
        if value is None:
            return self.optional
        if self.kind == "layers":
            return (isinstance(value, (tuple, list)) and len(value) > 0
                    and all(type(w) is int and w >= 1 for w in value))
        if isinstance(value, bool):
            return False  # True is an int to Python, never a learning rate or a layer count
        if self.kind == "int" and not isinstance(value, int):
            return False
        if not isinstance(value, (int, float)) or not math.isfinite(value):
            return False
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            return False
        if self.high is not None and (value > self.high or (self.high_open and value == self.high)):
            return False
        return True


POSITIVE_INT = Domain("int", "be a positive integer", low=1)
NON_NEGATIVE_INT = Domain("int", "be a non-negative integer", low=0)
AT_LEAST_TWO_INT = Domain("int", "be an integer >= 2", low=2)
POSITIVE = Domain("float", "be a positive finite number", low=0.0, low_open=True)
NON_NEGATIVE = Domain("float", "be >= 0 and finite", low=0.0)
FINITE = Domain("float", "be a finite number")
OPEN_UNIT = Domain("float", "lie in (0, 1)", low=0.0, high=1.0, low_open=True, high_open=True)
CLOSED_UNIT = Domain("float", "lie in [0, 1]", low=0.0, high=1.0)
HALF_OPEN_UNIT = Domain("float", "lie in (0, 1]", low=0.0, high=1.0, low_open=True)
AT_MOST_ONE = Domain("float", "be a finite number <= 1", high=1.0)
LAYERS = Domain("layers", "be a non-empty tuple of positive layer widths, e.g. (256, 256)")

# the names `check_domain` accepts for a domain
KINDS = {"positive int": POSITIVE_INT, "non-negative int": NON_NEGATIVE_INT, "int >= 2": AT_LEAST_TWO_INT,
         "positive": POSITIVE, "non-negative": NON_NEGATIVE, "finite": FINITE, "(0, 1)": OPEN_UNIT,
         "[0, 1]": CLOSED_UNIT, "(0, 1]": HALF_OPEN_UNIT, "<= 1": AT_MOST_ONE, "layers": LAYERS}

FIELD_DOMAINS: dict[str, Domain] = {
    # TrainConfig
    "steps": POSITIVE_INT, "batch_size": POSITIVE_INT, "calib_every": POSITIVE_INT,
    "log_every": POSITIVE_INT, "unroll": POSITIVE_INT,
    # networks
    "hidden": LAYERS, "critic_hidden": LAYERS.or_none(), "num_critics": AT_LEAST_TWO_INT,
    "log_std_min": FINITE, "log_std_max": FINITE,
    # optimisers (a rate of 0 trains nothing, a negative one ascends the loss)
    "actor_lr": POSITIVE, "critic_lr": POSITIVE, "value_lr": POSITIVE, "entropy_lr": POSITIVE,
    "lr": POSITIVE, "pinball_lr": POSITIVE, "alpha_prime_lr": POSITIVE.or_none(),
    "actor_lr_decay_steps": POSITIVE_INT.or_none(), "grad_clip": POSITIVE.or_none(),
    # Bellman backups and targets
    "gamma": CLOSED_UNIT, "tau": HALF_OPEN_UNIT, "target_period": NON_NEGATIVE_INT,
    "huber_delta": POSITIVE.or_none(),
    # entropy (SAC's eta: its log is the parameter, so it must be positive)
    "init_entropy": POSITIVE, "target_entropy": FINITE.or_none(),
    # conformal calibration
    "miscoverage": OPEN_UNIT, "calib_batch": POSITIVE_INT.or_none(), "scale_eps": POSITIVE,
    "score_eps": POSITIVE, "init_q_hat": NON_NEGATIVE, "q_hat_max": POSITIVE.or_none(),
    "value_scale_min": AT_MOST_ONE, "alpha_q": NON_NEGATIVE, "target_pessimism": NON_NEGATIVE,
    "diversity_weight": NON_NEGATIVE, "prior_scale": NON_NEGATIVE, "bc_weight": NON_NEGATIVE,
    # CQL
    "cql_weight": NON_NEGATIVE, "cql_num_actions": POSITIVE_INT, "cql_temperature": POSITIVE,
    "cql_target_action_gap": FINITE, "init_log_alpha_prime": FINITE, "log_alpha_prime_min": FINITE,
    "log_alpha_prime_max": FINITE,
    # IQL
    "expectile": OPEN_UNIT, "beta": NON_NEGATIVE, "max_weight": POSITIVE,
    # TD3+BC
    "q_weight": NON_NEGATIVE, "policy_freq": POSITIVE_INT, "policy_noise": NON_NEGATIVE,
    "noise_clip": NON_NEGATIVE, "expl_noise": NON_NEGATIVE,
    # ReBRAC
    "actor_bc": NON_NEGATIVE, "critic_bc": NON_NEGATIVE,
    # csac-group
    "num_groups": POSITIVE_INT, "kmeans_iters": POSITIVE_INT, "k_nearest": POSITIVE_INT,
    "pinball_steps": POSITIVE_INT, "min_group_size": NON_NEGATIVE_INT, "lcb_samples": POSITIVE_INT,
    "bin_feature": NON_NEGATIVE_INT, "group_seed": NON_NEGATIVE_INT, "group_l1_weight": NON_NEGATIVE,
    "group_radius": NON_NEGATIVE, "lambda_actor": NON_NEGATIVE,
    # bang-bang
    "a_max": HALF_OPEN_UNIT, "policy_epsilon": CLOSED_UNIT,
    # csac-rebrac's widths
    "width_scale": POSITIVE, "behavior_power": POSITIVE, "behavior_fit_steps": POSITIVE_INT,
    "behavior_fit_hidden": LAYERS, "rnd_hidden": LAYERS, "rnd_dim": POSITIVE_INT, "rnd_lr": POSITIVE,
}

# (lower, upper) field pairs that must be ordered where a config has both
ORDERED_PAIRS = (("log_std_min", "log_std_max"), ("log_alpha_prime_min", "log_alpha_prime_max"))

_SKIP = object()


def _concrete(value):
    """A Python scalar for Python / numpy / concrete JAX scalars; _SKIP for a traced value."""
    if value is None or isinstance(value, (bool, int, float, str, tuple, list)):
        return value
    try:
        array = np.asarray(value)  # a tracer refuses (TracerArrayConversionError)
    except Exception:
        return _SKIP
    if array.ndim != 0:
        return _SKIP  # a per-row grid column: sharding.check_grid checks its rows
    return array.item()


def check_domain(name: str, value, kind) -> None:
    """ValueError '<name> must <words>, got <value>' unless `value` is in the domain `kind` (a
    `Domain` or a key of `KINDS`). Traced values pass unchecked (see the module docstring)."""
    domain = KINDS[kind] if isinstance(kind, str) else kind
    value = _concrete(value)
    if value is _SKIP:
        return
    if not domain.contains(value):
        raise ValueError(f"{name} must {domain.words}, got {value!r}")


def check_fields(config, label: Optional[str] = None) -> None:
    """Check every field of the dataclass `config` that `FIELD_DOMAINS` knows, then the ordered
    pairs. label: how the config is named in messages (default: its class name)."""
    label = label or type(config).__name__
    names = {f.name for f in dataclasses.fields(config)}
    for name in sorted(names & FIELD_DOMAINS.keys()):
        check_domain(f"{label} field {name!r}", getattr(config, name), FIELD_DOMAINS[name])
    for low, high in ORDERED_PAIRS:
        if {low, high} <= names:
            lo, hi = _concrete(getattr(config, low)), _concrete(getattr(config, high))
            if lo is not _SKIP and hi is not _SKIP and not lo < hi:
                raise ValueError(f"{label} fields {low!r}={lo!r} and {high!r}={hi!r}: {low} must be "
                                 f"below {high}")


def check_flags(args, table: dict) -> None:
    """Check the command-line flags `table` names ({attribute of args: Domain or kind}); messages
    name the flag as typed ('--eval-episodes must be a positive integer, got 0')."""
    for name, kind in table.items():
        check_domain("--" + name.replace("_", "-"), getattr(args, name), kind)


def numeric_fields_without_domain(config) -> list[str]:
    """Fields of `config` whose value is a number or a tuple (not bool, not str) and that have no
    domain: what a new field must add to FIELD_DOMAINS."""
    out = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        numeric = isinstance(value, (int, float, tuple)) and not isinstance(value, bool)
        annotated = any(t in str(f.type) for t in ("int", "float", "tuple"))
        if (numeric or annotated) and f.name not in FIELD_DOMAINS:
            out.append(f.name)
    return out
