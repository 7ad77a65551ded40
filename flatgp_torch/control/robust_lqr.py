r"""``robust_lqr_exact``: this project's variant of the robust LQR of Greeff & Schoellig [5].

The controller of the forward control-affine posterior (the exact Gaussian bound of
:mod:`~flatgp_torch.control.robust`); the authors' inverse-GP version is
:class:`~flatgp_torch.control.robust_inverse.InverseRobustLQR`. Both are registered in
:data:`~flatgp_torch.control.controllers.CONTROLLERS`.
"""

from __future__ import annotations

import math
from typing import ClassVar

import numpy as np

from flatgp_torch.control.clf import ClfDesign, ClfTerms
from flatgp_torch.control.controller_base import (
    Controller,
    Decision,
    Diagnostics,
    Posterior,
    check_nominal,
    check_posterior,
    posterior_inputs,
    query_affine_form,
)
from flatgp_torch.control.ratio_bound import DEFAULT_CAP
from flatgp_torch.control.robust import FlatInputPrediction, flat_input_error_bound
from flatgp_torch.control.robust_settings import (
    DEFAULT_BOUNDARY_LAYER,
    DEFAULT_DELTA,
    RobustSettings,
)
from flatgp_torch.systems.base import FlatSystem

__all__ = ["RobustLQR"]


class RobustLQR(Controller):
    r"""This project's variant of the robust LQR of Greeff & Schoellig (IEEE L-CSS 2021): on the
    forward control-affine posterior instead of [5]'s inverse GP (that one is
    :class:`~flatgp_torch.control.robust_inverse.InverseRobustLQR`, ``robust_lqr``),

    .. math::

        v = v_{des} + \mu + v_{rob}, \qquad u = \hat\psi^{-1}(z, v), \qquad
        v_{rob} = -c\, \varsigma(w), \qquad
        \mu = \hat\psi(z, \bar u) - v_{des}, \quad \bar u = \frac{v_{des} - \gamma_1}{\gamma_2},

    where :math:`\mu` corrects the commanded flat input so that the posterior-mean flat input
    equals :math:`v_{des}`, and :math:`c` is recomputed at every step as the probability-
    :math:`\sqrt{1-\delta}` bound on the remaining flat-input error of
    :func:`~flatgp_torch.control.robust.flat_input_error_bound` (formula in
    :mod:`flatgp_torch.control.robust`). :math:`\varsigma(w) = \mathrm{sign}(w)` as in the
    authors' implementation; ``boundary_layer`` :math:`\varepsilon > 0` replaces it by
    :math:`\mathrm{clip}(w / \varepsilon, -1, 1)` to avoid chattering. The input is saturated
    under bounds (settings: :class:`~flatgp_torch.control.robust_settings.RobustSettings`).
    Diagnostics add ``bound`` (:math:`c`), ``bound_coverage``, ``bound_attained``, ``v_rob``
    and ``mu``; a bound that does not reach the probability within ``max_bound`` is used at
    ``max_bound`` and flagged as a fallback.

    One input and one flat output only (a ValueError otherwise): :math:`c` is a bound on the
    scalar flat-input error :math:`v - \hat v` in the direction :math:`\mathrm{sign}(w)`, and the
    correction :math:`\mu` divides by the scalar gain :math:`\gamma_2`. With :math:`p > 1` the
    robustness term would need a bound on :math:`w \cdot (v - \hat v)` for a vector
    :math:`w` and an input :math:`u \in \mathbb R^m` entering every output, which [5] does not
    give; the SOCP filter is this project's generalisation.
    """

    name: ClassVar[str] = "robust_lqr_exact"

    def __init__(
        self,
        posterior: Posterior,
        nominal: FlatSystem,
        clf: ClfDesign,
        input_bounds: tuple[float, float] | None = None,
        delta: float = DEFAULT_DELTA,
        max_bound: float = DEFAULT_CAP,
        boundary_layer: float = DEFAULT_BOUNDARY_LAYER,
    ) -> None:
        posterior = check_posterior(posterior)
        super().__init__(clf, input_bounds, posterior_inputs(posterior, clf))
        self.posterior = posterior
        self.nominal = check_nominal(nominal)
        self.settings = RobustSettings(delta, max_bound, boundary_layer)

    def decide(self, z: np.ndarray, terms: ClfTerms) -> Decision:
        v_des = terms.v_nom
        form = query_affine_form(self.posterior, z)
        if form is None:
            return Decision(math.nan, "nonfinite_posterior")
        alpha_hat, beta_hat = self.nominal.alpha_beta_of_floats(z.tolist())
        gain = form.c1
        if not (gain != 0.0 and math.isfinite(alpha_hat) and beta_hat != 0.0):
            return Decision(math.nan, "degenerate_gain")
        u_mean = (v_des - form.c0) / gain
        if not math.isfinite(u_mean):
            return Decision(math.nan, "degenerate_gain")
        mu = alpha_hat + beta_hat * u_mean - v_des
        prediction = FlatInputPrediction.from_affine_form(
            form, u=u_mean, nominal_beta=beta_hat, v_target=v_des
        )
        settings = self.settings
        direction = settings.direction(terms.w)
        bound = flat_input_error_bound(
            prediction,
            direction=direction,
            probability=settings.probability,
            max_bound=settings.max_bound,
        )
        v_rob = -bound.value * direction
        v = v_des + mu + v_rob
        extras: Diagnostics = {
            "bound": bound.value,
            "bound_coverage": bound.coverage,
            "bound_attained": bound.attained,
            "v_rob": v_rob,
            "mu": mu,
        }
        status = "ok" if bound.attained else "bound_not_attained"
        return Decision(
            float(self.nominal.inverse(z, v)), status, fallback=not bound.attained, extras=extras
        )
