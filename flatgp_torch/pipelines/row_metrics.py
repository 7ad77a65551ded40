r"""The metrics of one closed-loop rollout, as result-row fields (:mod:`flatgp_torch.report.results`).

Shared by every row: the tracking-error statistics of an error magnitude :math:`|e_t|`
(:func:`error_fields`: mean, RMS and maximum over the control steps) and the controller's
per-step record (:func:`decision_fields`: decision time statistics, fallbacks, the CLF
decrease condition on the true plant, saturation, CLF-slack activity).

A plant with :math:`p` flat outputs and :math:`m` inputs (:func:`multi_output_fields`) is scored
on the Euclidean error :math:`e_t = \|y_t - y^{ref}_t\|_2` of the flat outputs
:math:`y = (z_{o_1}, \dots, z_{o_p})` (``output_indices``), and per output on
:math:`y_{i,t} - y^{ref}_{i,t}`; per input :math:`j` it records :math:`\mathrm{mean}_t |u_{j,t}|`,
:math:`\max_t |u_{j,t}|`, the share of steps on a bound of that input and the total variation
:math:`\sum_k |u_{j,k+1} - u_{j,k}|`, with ``total_variation_u`` :math:`= \sum_k \|\Delta u_k\|_1`
and ``rms_delta_u`` :math:`= (\mathrm{mean}_k \|\Delta u_k\|_2^2)^{1/2}`; and per flat-state chance
constraint :math:`a_j^\top z \le b_j` the share of control steps after the first at which the
TRUE flat state violated it (the constraint holds one step ahead of each decision), and for a
filter that reports them (``chance_slacks``) the share of steps with a positive slack
:math:`s_j` (the constraint could not be held with its probability under the GP).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from flatgp_torch.control.controller_base import saturation_reach
from flatgp_torch.simulation import Rollout

__all__ = [
    "chance_slack_rates",
    "decision_fields",
    "error_fields",
    "multi_output_fields",
    "on_bound",
    "violation_rates",
]


def error_fields(magnitude: np.ndarray) -> dict[str, float]:
    """``mean_abs_error``, ``rms_error``, ``max_abs_error`` of the error magnitudes ``(T,)``."""
    return {
        "mean_abs_error": float(np.mean(magnitude)),
        "rms_error": float(np.sqrt(np.mean(magnitude**2))),
        "max_abs_error": float(np.max(magnitude)),
    }


def decision_fields(rollout: Rollout, has_slack: bool, *, timed: bool) -> dict[str, Any]:
    """Decision time statistics (``None`` unless ``timed``), fallbacks, CLF condition rate,
    saturation and slack activity."""
    times = np.asarray(rollout.diagnostics["solve_time_s"], dtype=np.float64)
    slack = np.asarray(rollout.diagnostics["slack"], dtype=np.float64) if has_slack else None
    return {
        "step_time_median_s": float(np.median(times)) if timed else None,
        "step_time_mean_s": float(np.mean(times)) if timed else None,
        "step_time_std_s": float(np.std(times)) if timed else None,
        "step_time_p99_s": float(np.percentile(times, 99)) if timed else None,
        "fallbacks": int(np.sum(rollout.diagnostics["fallback"].astype(bool))),
        "clf_condition_rate": float(np.mean(rollout.clf_condition)),
        "saturation_rate": float(np.mean(rollout.diagnostics["saturated"].astype(bool))),
        "slack_active_rate": float(np.mean(slack > 0.0)) if slack is not None else None,
    }


def on_bound(u: np.ndarray, bounds: tuple[float, float] | None) -> np.ndarray:
    """Steps at which the input channel ``u`` ``(T,)`` lies on one of its ``bounds`` (within
    :func:`~flatgp_torch.control.controller_base.saturation_reach` of it, the reach of the
    controllers' own ``saturated`` diagnostic)."""
    if bounds is None:
        return np.zeros(u.shape, dtype=bool)
    low, high = bounds
    return (u <= low + saturation_reach(low)) | (u >= high - saturation_reach(high))


def violation_rates(
    z_true: np.ndarray, constraints: Sequence[tuple[Sequence[float], float]]
) -> list[float]:
    r"""Per constraint ``(a, b)``: the share of steps ``1 .. T-1`` with :math:`a^\top z > b`."""
    later = z_true[1:]
    return [float(np.mean(later @ np.asarray(a, dtype=np.float64) > b)) for a, b in constraints]


def chance_slack_rates(diagnostics: Mapping[str, np.ndarray]) -> list[float] | None:
    """Per chance constraint, the share of steps with a positive slack (``None``: the
    controller reports no ``chance_slacks``)."""
    slacks = diagnostics.get("chance_slacks")
    if slacks is None or slacks.dtype == object:
        return None
    values = np.asarray(slacks, dtype=np.float64).reshape(slacks.shape[0], -1)
    return np.mean(values > 0.0, axis=0).tolist()


def multi_output_fields(
    rollout: Rollout,
    output_indices: Sequence[int],
    channel_bounds: Sequence[tuple[float, float] | None] | None,
    constraints: Sequence[tuple[Sequence[float], float]],
) -> dict[str, Any]:
    """The error, input and constraint fields of a multi-output / multi-input rollout (module
    docstring); ``channel_bounds`` ``None``: unconstrained."""
    index = list(output_indices)
    error = rollout.z_true[:, index] - rollout.z_ref[:, index]
    u = np.asarray(rollout.u, dtype=np.float64).reshape(rollout.t.size, -1)
    delta_u = np.diff(u, axis=0)
    bounds = [None] * u.shape[1] if channel_bounds is None else list(channel_bounds)
    saturated = np.column_stack([on_bound(u[:, j], b) for j, b in enumerate(bounds)])
    return {
        **error_fields(np.linalg.norm(error, axis=1)),
        "output_mean_abs_errors": np.mean(np.abs(error), axis=0).tolist(),
        "output_rms_errors": np.sqrt(np.mean(error**2, axis=0)).tolist(),
        "output_max_abs_errors": np.max(np.abs(error), axis=0).tolist(),
        "input_mean_abs": np.mean(np.abs(u), axis=0).tolist(),
        "input_max_abs": np.max(np.abs(u), axis=0).tolist(),
        "input_saturation_rates": np.mean(saturated, axis=0).tolist(),
        "input_total_variation": np.sum(np.abs(delta_u), axis=0).tolist(),
        "saturation_rate": float(np.mean(np.any(saturated, axis=1))),
        "total_variation_u": float(np.sum(np.abs(delta_u))),
        "rms_delta_u": float(np.sqrt(np.mean(np.sum(delta_u**2, axis=1)))) if delta_u.size else 0.0,
        "constraint_violation_rates": violation_rates(rollout.z_true, constraints) or None,
        "constraint_slack_active_rates": chance_slack_rates(rollout.diagnostics),
    }
