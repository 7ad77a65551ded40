r"""Calibration of a GP posterior: coverage of :math:`\mu \pm k\sigma` and a conformal :math:`\beta^{1/2}`.

For samples :math:`(z_i, u_i, v_i)` with posterior mean :math:`\mu_i` and standard deviation
:math:`\sigma_i` the coverage at scale :math:`k` is

.. math:: c_k = \frac1M \sum_{i=1}^M \mathbb 1\big[|\mu_i - v_i| \le k\,\sigma_i\big],

which a calibrated Gaussian posterior puts at its nominal level
:math:`\ell_k = 2\Phi(k) - 1` (68.3%, 95.4%, 99.7% for :math:`k = 1, 2, 3`). The variance is
the *latent* one, :math:`\sigma^2 = \mathrm{Var}[\psi(z, u)]` without the likelihood's noise,
because :math:`v_i` is the noise-free flat input :math:`\psi(z_i, u_i)` of the plant (in the
held-out check and along evaluation trajectories alike).

Split-conformal :math:`\beta^{1/2}` (``gp.calibrate_beta``): with scores
:math:`s_i = |\mu_i - \hat v_i| / \sigma_i` on the held-out block of the training run
(:math:`\hat v_i` its EKF-estimated targets, the only targets a real experiment has, so the
scale also absorbs the estimation error) and level :math:`\ell` = :data:`CALIBRATION_LEVEL`,

.. math:: \beta^{1/2} = s_{(\lceil (M+1)\ell \rceil)},

the :math:`\lceil (M+1)\ell\rceil`-th smallest score; for exchangeable samples a new one is
then covered with probability at least :math:`\ell` (Vovk et al., 2005).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

__all__ = [
    "CALIBRATION_LEVEL",
    "COVERAGE_SCALES",
    "Calibration",
    "calibration",
    "conformal_beta_half",
    "nominal_level",
]

#: The scales k of the coverage table.
COVERAGE_SCALES: tuple[int, ...] = (1, 2, 3)
#: Coverage level of the split-conformal :math:`\beta^{1/2}`.
CALIBRATION_LEVEL = 0.95


def nominal_level(k: float) -> float:
    r"""The Gaussian probability :math:`2\Phi(k) - 1` of :math:`|X - \mu| \le k\sigma`."""
    return float(2.0 * stats.norm.cdf(k) - 1.0)


@dataclass(frozen=True)
class Calibration:
    """Coverage :math:`c_k` per scale ``k`` of :data:`COVERAGE_SCALES` over ``num_points`` samples."""

    coverage: dict[int, float]
    num_points: int

    def to_data(self) -> dict[str, object]:
        return {
            "num_points": self.num_points,
            "variance": "latent",
            "coverage": {str(k): value for k, value in self.coverage.items()},
            "nominal": {str(k): nominal_level(k) for k in self.coverage},
        }


def _scores(mean: np.ndarray, sigma: np.ndarray, target: np.ndarray) -> np.ndarray:
    mean, sigma, target = (np.asarray(a, dtype=np.float64).ravel() for a in (mean, sigma, target))
    if not mean.shape == sigma.shape == target.shape or mean.size == 0:
        raise ValueError(
            f"mean, sigma and target need one non-empty shape, got {mean.shape}, {sigma.shape},"
            f" {target.shape}"
        )
    error = np.abs(mean - target)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(error == 0.0, 0.0, error / sigma)


def calibration(
    mean: np.ndarray,
    sigma: np.ndarray,
    target: np.ndarray,
    scales: Sequence[int] = COVERAGE_SCALES,
) -> Calibration:
    r"""Coverage :math:`c_k` of ``target`` by ``mean`` :math:`\pm k` ``sigma`` for each ``k``."""
    scores = _scores(mean, sigma, target)
    return Calibration({k: float(np.mean(scores <= k)) for k in scales}, int(scores.size))


def conformal_beta_half(
    mean: np.ndarray, sigma: np.ndarray, target: np.ndarray, level: float = CALIBRATION_LEVEL
) -> float:
    r"""The split-conformal :math:`\beta^{1/2}` of the module docstring.

    Raises:
        ValueError: ``level`` outside (0, 1), or too few samples for it
            (:math:`\lceil (M+1)\ell\rceil > M`), or a zero ``sigma`` with a nonzero error.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    scores = np.sort(_scores(mean, sigma, target))
    rank = math.ceil((scores.size + 1) * level)
    if rank > scores.size:
        raise ValueError(f"{scores.size} held-out samples are too few for level {level}")
    value = float(scores[rank - 1])
    if not math.isfinite(value):
        raise ValueError("a held-out sample has zero posterior variance but a nonzero error")
    return value
