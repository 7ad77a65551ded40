r"""The evaluation's records per posterior: training summaries, GP calibration, bound coverage.

A training run holds one posterior per (training seed, targets) pair
(:mod:`~flatgp_torch.pipelines.seed_runs`, :mod:`~flatgp_torch.pipelines.run_posteriors`); the
report and ``calibration.json`` name each by :func:`posterior_key`, ``"<seed>/<targets>"``
(e.g. ``"0/ekf"``, ``"3/exact"``). Trajectory coverage of a posterior is the mean over the
rollouts that read it of the per-rollout coverage of :math:`\mu \pm k\sigma` (latent variance).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from flatgp_torch.pipelines.rollout_tasks import BoundCheck, RolloutOutcome
from flatgp_torch.report.calibration import COVERAGE_SCALES

__all__ = [
    "bound_coverage_record",
    "calibration_record",
    "posterior_key",
    "posterior_summaries",
    "trajectory_calibration",
]

#: Targets of a summary that does not record them (runs before ``training.targets``).
_UNRECORDED_TARGETS = "ekf"


def posterior_key(training_seed: int | None, targets: str) -> str:
    """``"<training seed>/<targets>"``: the name of one posterior of a run."""
    return f"{training_seed}/{targets}"


def posterior_summaries(
    seed_summaries: Mapping[int | None, Mapping[str, Any]],
) -> dict[str, dict[str, Any]]:
    """Every posterior's training-summary entries (``fit``, ``hyperparameters``, ``held_out``,
    ``evaluation_reference``, ``beta_half``, ``beta_half_source``) by :func:`posterior_key`:
    each seed's main targets from the top of its summary, the others from ``by_targets``."""
    found: dict[str, dict[str, Any]] = {}
    for seed, summary in seed_summaries.items():
        main = summary.get("targets", _UNRECORDED_TARGETS)
        found[posterior_key(seed, str(main))] = dict(summary)
        others = summary.get("by_targets")
        for targets, entry in (others if isinstance(others, Mapping) else {}).items():
            source = summary.get("beta_half_source", "config")
            found[posterior_key(seed, str(targets))] = {"beta_half_source": source, **entry}
    return found


def trajectory_calibration(
    keys: Sequence[str], outcomes: Sequence[RolloutOutcome]
) -> dict[str, Any]:
    """Mean coverage per k over the rollouts of each posterior (``keys[i]``: the posterior
    :func:`posterior_key` that rollout ``i`` read)."""
    groups: dict[str, list[RolloutOutcome]] = {}
    for key, outcome in zip(keys, outcomes, strict=True):
        groups.setdefault(key, []).append(outcome)
    return {
        key: {
            "rollouts": len(group),
            "coverage": {
                str(k): float(np.mean([o.calibration.coverage[k] for o in group]))
                for k in COVERAGE_SCALES
            },
        }
        for key, group in groups.items()
    }


def calibration_record(
    summaries: Mapping[str, Mapping[str, Any]], trajectories: Mapping[str, Any]
) -> dict[str, Any]:
    """Per posterior: held-out and evaluation-reference calibration, the beta^(1/2) it was
    checked with, and the coverage along the evaluation trajectories that read it."""
    return {
        key: {
            "beta_half": summary.get("beta_half"),
            "beta_half_source": summary.get("beta_half_source", "config"),
            "held_out": summary.get("held_out", {}).get("calibration"),
            "evaluation_reference": summary.get("evaluation_reference", {}).get("calibration"),
            "trajectories": trajectories.get(key),
        }
        for key, summary in summaries.items()
    }


def bound_coverage_record(outcomes: Sequence[RolloutOutcome]) -> list[dict[str, Any]]:
    """Per controller with a bound and state feedback: the mean coverage of its bound on the
    true plant over its rollouts (and the worst rollout's), the mean share of steps with the
    bound at its cap, and the probability the bound was computed for."""
    groups: dict[tuple[str, str], list[BoundCheck]] = {}
    for outcome in outcomes:
        if outcome.bound is not None:
            key = (outcome.row["controller"], outcome.row["state_feedback"])
            groups.setdefault(key, []).append(outcome.bound)
    return [
        {
            "controller": controller,
            "state_feedback": feedback,
            "rollouts": len(group),
            "coverage": float(np.mean([check.coverage for check in group])),
            "worst_rollout": float(min(check.coverage for check in group)),
            "at_cap": float(np.mean([check.at_cap for check in group])),
            "probability": group[0].probability,
        }
        for (controller, feedback), group in groups.items()
    ]
