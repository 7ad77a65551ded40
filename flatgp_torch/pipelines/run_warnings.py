r"""Warnings that matter: a run that finished but whose numbers should not be trusted as they are.

Recorded under ``warnings`` in the training ``summary.json`` and shown first in ``report.md``:

* the GP is worse than the nominal model on a check set: :math:`\mathrm{RMSE}(\mu) >
  \mathrm{RMSE}(\hat\psi)` (the learned model would make the controllers worse, not better);
* the bound coverage is far below the level of a calibrated Gaussian posterior,
  :math:`\operatorname{erf}(\beta^{1/2}/\sqrt 2) - \text{coverage} >`
  :data:`COVERAGE_SHORTFALL` (the SOCP's chance constraint then does not hold);
* an evaluation reference frequency :math:`\omega` beyond the controller's bandwidth, the
  magnitude of the slowest closed-loop pole :math:`\min_i |\lambda_i(A - BK)|` of the LQR;
* a reference the plant cannot follow: along :math:`t = 0, \Delta t, \dots` the true plant's
  flat maps give the state :math:`x = \phi(z_{ref})` and the input
  :math:`u_{ref} = \psi^{-1}(z_{ref}, v_{ref})` that track it exactly; a state that does not
  map back to :math:`z_{ref}` (the map clipped it, e.g. the quadrotor's
  :math:`|\sin\theta| > 1`) or a non-finite input means the reference leaves the plant's
  feasible set, and :math:`u_{ref}` outside an evaluated input bound means the bound must bind.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from flatgp_torch.config import ExperimentConfig
from flatgp_torch.config_plant import InputBounds, is_per_channel
from flatgp_torch.control.clf import ClfDesign
from flatgp_torch.pipelines.components import Components, reference_from_config
from flatgp_torch.references import Reference
from flatgp_torch.report.context import calibrated_coverage
from flatgp_torch.systems import FlatSystem

__all__ = [
    "COVERAGE_SHORTFALL",
    "FLAT_MAP_RTOL",
    "closed_loop_bandwidth",
    "evaluation_warnings",
    "posterior_check_warnings",
    "reference_feasibility_warnings",
]

#: Coverage this far (absolute fraction) below the calibrated level is reported.
COVERAGE_SHORTFALL = 0.2
#: Relative mismatch of :math:`\phi^{-1}(\phi(z_{ref}))` and :math:`z_{ref}` beyond which the
#: plant's flat map has left its domain (a clipped or non-finite state).
FLAT_MAP_RTOL = 1e-9


def posterior_check_warnings(
    checks: Mapping[str, Mapping[str, Any]], beta_half: float
) -> list[str]:
    """Warnings of the training summary's posterior checks (name -> rmse, nominal_rmse, coverage,
    input_gain_sign_agreement)."""
    found = []
    expected = calibrated_coverage(beta_half)
    for name, check in checks.items():
        rmse, nominal = check["rmse"], check["nominal_rmse"]
        if rmse > nominal:
            found.append(
                f"GP worse than the nominal model on {name}: RMSE {rmse:.4g} vs nominal {nominal:.4g}"
            )
        if expected - check["coverage"] > COVERAGE_SHORTFALL:
            found.append(
                f"coverage on {name} is {check['coverage']:.1%}, far below the"
                f" {expected:.1%} of a calibrated posterior at beta^(1/2) = {beta_half:g}"
            )
        agreement = check.get("input_gain_sign_agreement")
        if agreement is not None and agreement < 1.0:
            found.append(
                f"the GP's input gain d mu/du has the opposite sign of the nominal model's on"
                f" {1.0 - agreement:.1%} of {name}: a controller that inverts it pushes the wrong way"
            )
    return found


def closed_loop_bandwidth(clf: ClfDesign) -> float:
    r""":math:`\min_i |\lambda_i(A - BK)|` in rad/s: the slowest closed-loop pole of the LQR."""
    return float(np.min(np.abs(np.linalg.eigvals(clf.A - clf.B @ clf.K))))


def evaluation_warnings(
    config: ExperimentConfig,
    components: Components,
    seed_summaries: Mapping[int | None, Mapping[str, Any]],
) -> list[str]:
    """The training run's warnings, every training seed's (``"training seed s: ..."`` when the
    run has several), then the evaluation's: every omega beyond the bandwidth and every
    reference the plant cannot follow or whose exact tracking needs an input beyond a bound."""
    several = len(seed_summaries) > 1
    found = [
        f"training seed {seed}: {warning}" if several and seed is not None else warning
        for seed, summary in seed_summaries.items()
        for warning in summary.get("warnings", ())
        if isinstance(warning, str)
    ]
    bandwidth = closed_loop_bandwidth(components.clf)
    evaluation = config.evaluation
    for index, scenario in enumerate(evaluation.scenarios):
        for omega in scenario.omegas:
            if omega > bandwidth:
                found.append(
                    f"evaluation.scenarios.{index}: omega {omega:g} rad/s is beyond the"
                    f" controller's bandwidth {bandwidth:.3g} rad/s (slowest closed-loop pole)"
                )
        for spec in scenario.references():
            key = f"evaluation.scenarios.{index} (omega {spec.omega:g})"
            found += reference_feasibility_warnings(
                key, reference_from_config(spec, key), components.plant,
                duration=evaluation.duration, dt=evaluation.control_dt,
                input_bounds=evaluation.input_bounds,
            )  # fmt: skip
    return found


def reference_feasibility_warnings(
    key: str,
    reference: Reference,
    plant: FlatSystem,
    *,
    duration: float,
    dt: float,
    input_bounds: tuple[InputBounds, ...] = (None,),
) -> list[str]:
    """Warnings for a reference that leaves ``plant``'s feasible set or needs an input beyond a
    bound (see the module docstring); ``key`` names the reference in the message."""
    t = np.arange(round(duration / dt) + 1) * dt
    orders = plant.flat_orders if plant.num_outputs > 1 else plant.flat_order
    z_ref, v_ref = reference.flat(t, orders)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        z_back = plant.state_to_flat(plant.flat_to_state(z_ref))
        u_ref = np.asarray(plant.inverse(z_ref, v_ref), dtype=np.float64).reshape(t.size, -1)
    round_trip = np.all(np.abs(z_back - z_ref) <= FLAT_MAP_RTOL * (1.0 + np.abs(z_ref)), axis=-1)
    feasible = round_trip & np.all(np.isfinite(u_ref), axis=-1)
    if not np.all(feasible):
        first = float(t[np.argmin(feasible)])
        return [
            f"{key}: the plant cannot follow this reference: no state of the plant has its flat"
            f" state on {np.mean(~feasible):.1%} of the run (first at t = {first:g} s)"
        ]
    found = []
    for bounds in input_bounds:
        if bounds is None:
            continue
        channels = enumerate(bounds) if is_per_channel(bounds) else [(0, bounds)]
        for j, channel in channels:
            if channel is None:
                continue
            name = f"u{j + 1}" if is_per_channel(bounds) else "u"
            peak = float(np.max(np.abs(u_ref[:, j])))
            outside = (u_ref[:, j] < channel[0]) | (u_ref[:, j] > channel[1])
            if np.any(outside):
                found.append(
                    f"{key}: tracking it exactly needs {name} up to {peak:.4g} in magnitude,"
                    f" outside the input bound [{channel[0]:g}, {channel[1]:g}] on"
                    f" {np.mean(outside):.1%} of the run"
                )
    return found
