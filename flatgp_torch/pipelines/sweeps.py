r"""Sweeps: the evaluation repeated over the cartesian product of config values.

A sweep ``KEY=[v1, v2, ...]`` names a dotted config key that evaluation reads (a section of
:func:`flatgp_torch.config.keys_read_by` ``("evaluate")``, e.g.
``controllers.4.params.rho=[625, 1e4, 1e6]``) and its values. Several sweeps form the
cartesian product of their values, the first sweep varying slowest; each *point* of the product
is a mapping key -> value, applied to the config with :func:`flatgp_torch.config.apply_overrides`
and validated like any override. Every result row of a point carries that mapping as ``sweep``.
"""

from __future__ import annotations

import itertools
import json
from collections.abc import Mapping, Sequence
from typing import Any

from flatgp_torch.config import (
    ConfigError,
    ExperimentConfig,
    apply_overrides,
    from_dict,
    keys_read_by,
    parse_override,
    to_dict,
)

__all__ = ["SweepPoint", "apply_point", "check_sweep", "parse_sweep", "sweep_points"]

SweepPoint = Mapping[str, Any]


def parse_sweep(text: str) -> tuple[str, tuple[Any, ...]]:
    """``"a.b=[v1, v2]"`` -> ``("a.b", (v1, v2))``.

    Raises:
        ConfigError: not ``KEY=[...]``, an empty or repeated value list, or a key in a section
            that evaluation does not read.
    """
    keys, values = parse_override(text)
    return check_sweep(".".join(keys), values)


def check_sweep(key: str, values: Any) -> tuple[str, tuple[Any, ...]]:
    """Validate one sweep ``key`` -> ``values`` (the rules of :func:`parse_sweep`)."""
    if isinstance(values, tuple):
        values = list(values)
    if not isinstance(values, list) or not values:
        raise ConfigError(key, f"--sweep expects a non-empty list of values, got {values!r}")
    if len({json.dumps(value, sort_keys=True) for value in values}) != len(values):
        raise ConfigError(key, f"--sweep values repeat: {values}")
    section = key.split(".")[0]
    if section not in keys_read_by("evaluate") or key.startswith("evaluation.sweeps"):
        raise ConfigError(
            key, f"--sweep: evaluation does not read {key!r}; it reads the sections"
            f" {', '.join(keys_read_by('evaluate'))}"
        )  # fmt: skip
    return key, tuple(values)


def sweep_points(sweeps: Sequence[tuple[str, Sequence[Any]]]) -> list[dict[str, Any]]:
    """The cartesian product of the sweeps' values (``[{}]`` without sweeps).

    Raises:
        ConfigError: a key swept twice.
    """
    keys = [key for key, _ in sweeps]
    repeated = sorted({key for key in keys if keys.count(key) > 1})
    if repeated:
        raise ConfigError(repeated[0], "--sweep names this key twice")
    return [
        dict(zip(keys, values, strict=True))
        for values in itertools.product(*(values for _, values in sweeps))
    ]


def apply_point(config: ExperimentConfig, point: SweepPoint) -> ExperimentConfig:
    """``config`` with every key of ``point`` set to its value, validated.

    Raises:
        ConfigError: naming the key, for a path that does not exist or an invalid value.
    """
    if not point:
        return config
    overrides = [f"{key}={json.dumps(value)}" for key, value in point.items()]
    return from_dict(apply_overrides(to_dict(config), overrides))
