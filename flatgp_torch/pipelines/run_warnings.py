r"""Warnings that matter: a run that finished but whose numbers should not be trusted as they are.

Recorded under ``warnings`` in the training ``summary.json`` and shown first in ``report.md``:

* the GP is worse than the nominal model on a check set: :math:`\mathrm{RMSE}(\mu) >
  \mathrm{RMSE}(\hat\psi)` (the learned model would make the controllers worse, not better);
* the bound coverage is far below the level of a calibrated Gaussian posterior,
  :math:`\operatorname{erf}(\beta^{1/2}/\sqrt 2) - \text{coverage} >`
  :data:`COVERAGE_SHORTFALL` (the SOCP's chance constraint then does not hold);
* an evaluation reference frequency :math:`\omega` beyond the controller's bandwidth, the
  magnitude of the slowest closed-loop pole :math:`\min_i |\lambda_i(A - BK)|` of the LQR.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from flatgp_torch.config import ExperimentConfig
from flatgp_torch.control.clf import ClfDesign
from flatgp_torch.pipelines.components import Components
from flatgp_torch.report.context import calibrated_coverage

__all__ = [
    "COVERAGE_SHORTFALL",
    "closed_loop_bandwidth",
    "evaluation_warnings",
    "posterior_check_warnings",
]

#: Coverage this far (absolute fraction) below the calibrated level is reported.
COVERAGE_SHORTFALL = 0.2


def posterior_check_warnings(
    checks: Mapping[str, Mapping[str, Any]], beta_half: float
) -> list[str]:
    """Warnings of the training summary's posterior checks (name -> rmse, nominal_rmse, coverage)."""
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
    return found


def closed_loop_bandwidth(clf: ClfDesign) -> float:
    r""":math:`\min_i |\lambda_i(A - BK)|` in rad/s: the slowest closed-loop pole of the LQR."""
    return float(np.min(np.abs(np.linalg.eigvals(clf.A - clf.B @ clf.K))))


def evaluation_warnings(
    config: ExperimentConfig, components: Components, training_summary: Mapping[str, Any]
) -> list[str]:
    """The training run's warnings, then every evaluation omega beyond the bandwidth."""
    found = [str(w) for w in training_summary.get("warnings", ()) if isinstance(w, str)]
    bandwidth = closed_loop_bandwidth(components.clf)
    for index, scenario in enumerate(config.evaluation.scenarios):
        for omega in scenario.omegas:
            if omega > bandwidth:
                found.append(
                    f"evaluation.scenarios.{index}: omega {omega:g} rad/s is beyond the"
                    f" controller's bandwidth {bandwidth:.3g} rad/s (slowest closed-loop pole)"
                )
    return found
