r"""Experiment configuration: a typed, frozen schema loaded from YAML.

One frozen dataclass per section; the defaults are the paper's quadrotor experiment
(Greeff, Hall & Schoellig, CDC 2021, section V), so a YAML file only lists what it changes::

    system:      plant and nominal model (registry name + physical parameters)
    sensor:      measurement model and noise
    ekf:         flat-state EKF (process noise, RTS smoothing of the training data)
    lqr:         Q, R of the LQR outer loop; also the CLF V(e) = e^T P e of every controller
    training:    data collection (reference, duration, rates, number of GP points, seed)
    gp:          kernel blocks, prior mean, marginal-likelihood fit
    controllers: the controllers to evaluate and their parameters
    evaluation:  scenarios, input-bound settings, seeds, state feedback (EKF or true state)
    execution:   where the independent tasks of a run execute
    output:      where run directories go
    state_constraints: half-space chance constraints on the flat state (the SOCP filters)

Loading is strict (:mod:`flatgp_torch.schema`, :mod:`flatgp_torch.strict_yaml`): unknown
keys, wrong types, out-of-range values, duplicate YAML keys, non-JSON YAML tags and cross-field
inconsistencies (durations vs ``control_dt``, omegas vs the Nyquist rate, seeds beyond the
int64 range, an ``output.name`` escaping ``runs_root``) raise :class:`ConfigError` with one line
naming the dotted key path (and the nearest valid key for a typo), before any run starts.
The schema (the section dataclasses) lives in :mod:`flatgp_torch.config_schema`; this module
builds, serialises, overrides and loads it. :func:`keys_read_by` tells which sections a
pipeline stage reads, so the CLI can warn about overrides a stage ignores
(:func:`ignored_overrides`).
"""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

from flatgp_torch.config_schema import (
    SEED_LIMIT,
    ConfigError,
    ControllerConfig,
    EkfConfig,
    EvaluationConfig,
    ExperimentConfig,
    GpConfig,
    KernelConfig,
    LqrConfig,
    OutputConfig,
    OutputscalePriorConfig,
    ReferenceConfig,
    ScenarioConfig,
    SensorConfig,
    StateConstraintConfig,
    SystemConfig,
    TrainingConfig,
    default_controllers,
)
from flatgp_torch.schema import SchemaError, build, describe, to_data
from flatgp_torch.strict_yaml import load_strict

__all__ = [
    "SEED_LIMIT",
    "STAGES",
    "ConfigError",
    "ControllerConfig",
    "EkfConfig",
    "EvaluationConfig",
    "ExperimentConfig",
    "GpConfig",
    "KernelConfig",
    "LqrConfig",
    "OutputConfig",
    "OutputscalePriorConfig",
    "ReferenceConfig",
    "ScenarioConfig",
    "SensorConfig",
    "StateConstraintConfig",
    "SystemConfig",
    "TrainingConfig",
    "apply_overrides",
    "config_hash",
    "default_controllers",
    "dump_yaml",
    "from_dict",
    "ignored_overrides",
    "keys_read_by",
    "load_config",
    "parse_override",
    "to_dict",
]


def from_dict(raw: Mapping[str, Any]) -> ExperimentConfig:
    """Validate a (partial) mapping and return the resolved :class:`ExperimentConfig`."""
    try:
        return build(ExperimentConfig, raw)
    except SchemaError as error:
        raise ConfigError(error.key, error.reason) from None
    except RecursionError:
        raise ConfigError("", "the config nests too deeply (a recursive YAML alias?)") from None


def to_dict(config: Any) -> Any:
    """The resolved config as plain YAML/JSON data (tuples -> lists, mappings -> dicts)."""
    return to_data(config)


def config_hash(config: ExperimentConfig) -> str:
    """SHA-256 (hex, 16 digits) of the resolved config without its ``output`` section."""
    data = to_dict(config)
    del data["output"]
    canonical = json.dumps(data, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode("utf-8")).hexdigest()[:16]


def dump_yaml(config: ExperimentConfig) -> str:
    """The resolved config as YAML text; loading it gives back an equal config."""
    return yaml.safe_dump(to_dict(config), sort_keys=False, default_flow_style=None)


# ---------------------------------------------------------------------------------------------
# stages
# ---------------------------------------------------------------------------------------------

#: The config sections each pipeline stage reads. ``train`` also reads ``evaluation`` (the
#: nominal rollout on the first evaluation reference), ``controllers`` (the SOCP's
#: :math:`\beta^{1/2}` for the coverage check) and ``state_constraints`` (checked up front); ``evaluate`` reads neither ``training`` nor
#: ``gp`` (the trained posterior carries them).
STAGES: Mapping[str, tuple[str, ...]] = {
    "train": (
        "system",
        "sensor",
        "ekf",
        "lqr",
        "training",
        "gp",
        "controllers",
        "evaluation",
        "output",
        "execution",
        "state_constraints",
    ),
    "evaluate": (
        "system",
        "sensor",
        "ekf",
        "lqr",
        "controllers",
        "evaluation",
        "output",
        "execution",
        "state_constraints",
    ),
}


def keys_read_by(stage: str) -> tuple[str, ...]:
    """The top-level config sections that ``stage`` (a key of :data:`STAGES`) reads.

    >>> sorted(set(keys_read_by("train")) - set(keys_read_by("evaluate")))
    ['gp', 'training']
    """
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; valid: {', '.join(STAGES)}")
    return STAGES[stage]


def ignored_overrides(stage: str, overrides: Sequence[str]) -> list[str]:
    """The ``--set`` overrides (as given) whose section ``stage`` does not read.

    >>> ignored_overrides("evaluate", ["gp.iterations=5", "evaluation.seeds=[0]"])
    ['gp.iterations=5']
    """
    read = keys_read_by(stage)
    return [text for text in overrides if parse_override(text)[0][0] not in read]


# ---------------------------------------------------------------------------------------------
# overrides and loading
# ---------------------------------------------------------------------------------------------


def _yaml_problem(error: yaml.YAMLError, default: str) -> str:
    """`` (line L, column C): problem`` of a YAML error."""
    mark = getattr(error, "problem_mark", None)
    where = f" (line {mark.line + 1}, column {mark.column + 1})" if mark else ""
    return f"{where}: {getattr(error, 'problem', None) or default}"


def parse_override(text: str) -> tuple[list[str], Any]:
    """Split ``"a.b.c=value"`` into ``(["a", "b", "c"], value)``; the value is YAML (strict,
    :func:`~flatgp_torch.strict_yaml.load_strict`).

    >>> parse_override("gp.iterations=50")
    (['gp', 'iterations'], 50)
    >>> parse_override("evaluation.seeds=[0, 1]")
    (['evaluation', 'seeds'], [0, 1])
    """
    key, sep, value_text = text.partition("=")
    keys = [part.strip() for part in key.split(".")]
    if not sep or not all(keys) or not all(part.isprintable() for part in keys):
        raise ConfigError("--set", f"expected dotted.key=value, got {text!r}")
    try:
        value = load_strict(value_text) if value_text.strip() else None
    except yaml.YAMLError as error:
        problem = _yaml_problem(error, "invalid YAML")
        shown = value_text if len(value_text) <= 60 else value_text[:57] + "..."
        raise ConfigError(".".join(keys), f"--set value {shown!r}{problem}") from None
    return keys, value


def apply_overrides(raw: Mapping[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Return a deep copy of ``raw`` with each ``dotted.key=value`` override set.

    Missing intermediate mappings are created (validation then names unknown keys); an
    integer segment indexes a list, e.g. ``controllers.4.params.rho=100``. A path through a
    scalar or ``null`` is a :class:`ConfigError` naming it.
    """
    data: dict[str, Any] = copy.deepcopy(dict(raw))
    for text in overrides:
        keys, value = parse_override(text)
        node: Any = data
        for depth, key in enumerate(keys):
            dotted = ".".join(keys[: depth + 1])
            if isinstance(node, list):
                if not key.isdigit() or int(key) >= len(node):
                    raise ConfigError(dotted, f"no list entry {key!r} (length {len(node)})")
                index: str | int = int(key)
            elif isinstance(node, dict):
                index = key
            else:
                raise ConfigError(
                    ".".join(keys[:depth]),
                    f"cannot set key {key!r} inside the scalar value {describe(node)}",
                )
            if depth == len(keys) - 1:
                node[index] = value
            else:
                if isinstance(node, dict) and key not in node:
                    node[key] = {}
                node = node[index]
    return data


def load_config(path: str | Path, overrides: Sequence[str] = ()) -> ExperimentConfig:
    """Read, override and validate a YAML config file.

    ``output.name`` defaults to the file's stem. Every problem (missing or unreadable file,
    invalid YAML, a duplicate key or non-JSON tag, unknown key, wrong type, out-of-range value,
    inconsistent timing) raises :class:`ConfigError` with a one-line message. An override of
    ``controllers.<i>...`` in a file without ``controllers`` edits the default list.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
        raw = load_strict(text)
    except (OSError, UnicodeDecodeError) as error:
        reason = getattr(error, "strerror", None) or str(error)
        raise ConfigError("", f"cannot read config {str(path)!r}: {reason}") from None
    except yaml.YAMLError as error:
        problem = _yaml_problem(error, "syntax error")
        raise ConfigError("", f"invalid YAML in {str(path)!r}{problem}") from None
    except RecursionError:
        raise ConfigError("", f"config {str(path)!r} nests too deeply") from None
    raw = {} if raw is None else raw
    if not isinstance(raw, Mapping):
        raise ConfigError("", f"config {str(path)!r} must be a YAML mapping, got {describe(raw)}")
    edits_controllers = [text for text in overrides if text.strip().startswith("controllers.")]
    data = apply_overrides(raw, [text for text in overrides if text not in edits_controllers])
    if edits_controllers and "controllers" not in data:
        data["controllers"] = to_dict(from_dict(data).controllers)
    data = apply_overrides(data, edits_controllers)
    output = data.setdefault("output", {})
    if isinstance(output, dict):
        output.setdefault("name", path.stem)
    return from_dict(data)
