r"""High-probability bound on the flat-input error of the robust LQR (Greeff & Schoellig, 2021).

The robust LQR of Greeff & Schoellig ("Exploiting differential flatness for robust
learning-based tracking control using Gaussian processes", IEEE L-CSS 2021) commands the flat
input

.. math::

    v = v_{des} + \mu + v_{rob}, \qquad v_{rob} = -c\, \mathrm{sign}(w), \qquad
    u = \hat\psi^{-1}(z, v),

through the nominal model's inverse :math:`\hat\psi^{-1}(z, v) = (v - \hat\alpha(z)) /
\hat\beta(z)`, where :math:`\mu` is the learned correction and :math:`c` bounds, with
probability :math:`p = \sqrt{1 - \delta}`, the error :math:`\eta` between the flat input the
plant actually produces and the target :math:`v_{des} + v_{rob}`. If :math:`|\eta| \le c` then,
with :math:`w = e^\top P B` and the Riccati identity of :mod:`flatgp_torch.control.clf`,

.. math::

    \dot V = -e^\top S e + 2 w (v_{rob} + \eta) \le -e^\top S e - 2 |w| (c - |\eta|)
    \le -e^\top S e .

The bound's code was not published. The authors' controller (``quad_1D/controllers.py`` of
``utiasDSL/fmpc_socp``) evaluates a GP of the *inverse* correction at :math:`(z, v_{des})`, takes
:math:`\mu` as its mean, and passes to the unpublished ``bound_computation`` the numbers
:math:`(0,\ 1 + \partial\mu/\partial v,\ \sigma^2,\ \mathrm{Var}[\partial g/\partial v],\ 0,\
\sqrt{1-\delta})` — the moments of a ratio of two Gaussians (commanded-input error over the
derivative of the inverse map), as the mean value theorem gives. This module derives the
corresponding bound for our *forward* control-affine GP, where that ratio is resolved in closed
form and the bound is exact.

**Forward form.** Let :math:`\bar u` be the input that makes the posterior-mean flat input
equal :math:`v_{des}` and :math:`\bar v = \hat\psi(z, \bar u)` the corresponding commanded flat
input; the robust term shifts the command to :math:`\bar v + \delta`, :math:`\delta = v_{rob}`,
i.e. :math:`u = \bar u + \delta / \hat\beta`. As a function of the commanded flat input the
achieved one, :math:`\Phi(\bar v + \delta) = \alpha + \beta (\bar u + \delta/\hat\beta)`, is
Gaussian under the posterior with mean :math:`m` and variance :math:`s^2` whose Taylor series in
:math:`\delta` terminate (mean affine, variance quadratic):

.. math::

    m(\bar v + \delta) = m(\bar v) + m'\,\delta, \qquad
    s^2(\bar v + \delta) = s^2 + (s^2)'\,\delta + \sigma_{\Phi'}^2\,\delta^2,

with, for the affine form :math:`\mathrm{mean}(u) = c_0 + c_1 u`,
:math:`\mathrm{var}(u) = [1, u]\,\Sigma\,[1, u]^\top`,

.. math::

    m' = \frac{c_1}{\hat\beta}, \quad
    s^2 = \mathrm{var}(\bar u), \quad
    (s^2)' = \frac{2 (\Sigma_{01} + \Sigma_{11} \bar u)}{\hat\beta}, \quad
    \sigma_{\Phi'}^2 = \frac{\Sigma_{11}}{\hat\beta^2} = \mathrm{Var}\Bigl[\frac{\partial
    \Phi}{\partial v}\Bigr] .

Hence :math:`\eta = \Phi(\bar v + \delta) - (v_{des} + \delta)` is Gaussian,

.. math::

    \eta \sim \mathcal N\bigl(\epsilon_0 + (m' - 1)\,\delta,\;
    s^2 + (s^2)'\,\delta + \sigma_{\Phi'}^2 \delta^2\bigr), \qquad
    \epsilon_0 = m(\bar v) - v_{des},

and with :math:`\delta = -c\,\varsigma` (:math:`\varsigma = \mathrm{sign}(w)`, or a value in
:math:`[-1, 1]` inside a boundary layer) the bound is a root of the coverage equation

.. math::

    F(c) = \Pr\{|\eta| \le c\} = \Phi_{\mathcal N}\Bigl(\frac{c - \mu_\eta(c)}{\sigma_\eta(c)}\Bigr)
    - \Phi_{\mathcal N}\Bigl(\frac{-c - \mu_\eta(c)}{\sigma_\eta(c)}\Bigr) = p,

:math:`\Phi_{\mathcal N}` the standard normal CDF. In the inverse-GP form the same error is the
ratio of the commanded-input error to :math:`\partial \hat\psi^{-1}/\partial v`; with a forward
control-affine GP the ratio is already resolved, and keeping the dependence on :math:`v_{rob}`
(rather than evaluating the model at :math:`v_{des}` only) makes the bound exact. The root is
bracketed by doubling from :math:`z_{(1+p)/2}\, s + |\epsilon_0|` (the bound that ignores the
robust term) and refined by Brent's method; :math:`F(c) = p` exactly at the returned value. If
no :math:`c \le c_{max}` reaches :math:`p` (possible when :math:`|m' - 1| \ge 1`, i.e. the
posterior doubts the sign or size of the input gain), :math:`c_{max}` is returned and flagged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np
from scipy.optimize import brentq

from flatgp_torch.control.affine_form import SingleInputForm

__all__ = ["FlatInputPrediction", "RobustBound", "flat_input_error_bound"]

_STANDARD_NORMAL = NormalDist()


def _normal_cdf(x: float) -> float:
    return 0.5 * math.erfc(-x / math.sqrt(2.0))


@dataclass(frozen=True)
class FlatInputPrediction:
    r"""Posterior of the achieved flat input as a function of the commanded flat input.

    Expanded around the command :math:`\bar v` of input :math:`\bar u`; see the module
    docstring for the formulas.

    Attributes:
        mean_error: :math:`\epsilon_0 = m(\bar v) - v_{target}`.
        mean_slope: :math:`m' = \partial m / \partial v`.
        variance: :math:`s^2(\bar v)`.
        variance_slope: :math:`(s^2)' = \partial s^2 / \partial v`.
        slope_variance: :math:`\sigma^2_{\Phi'} = \tfrac12 \partial^2 s^2 / \partial v^2`, the
            posterior variance of :math:`\partial \Phi / \partial v`.
    """

    mean_error: float
    mean_slope: float
    variance: float
    variance_slope: float
    slope_variance: float

    @classmethod
    def from_affine_form(
        cls, form: SingleInputForm, *, u: float, nominal_beta: float, v_target: float
    ) -> FlatInputPrediction:
        r"""Build the expansion from the affine form at input ``u``.

        ``nominal_beta`` is :math:`\hat\beta(z)` of the nominal inverse that turns commanded flat
        inputs into plant inputs; ``v_target`` the flat input the command should produce.
        """
        if not (math.isfinite(nominal_beta) and nominal_beta != 0.0):
            raise ValueError(f"nominal_beta must be finite and nonzero, got {nominal_beta!r}")
        return cls(
            mean_error=form.mean(u) - v_target,
            mean_slope=form.c1 / nominal_beta,
            variance=form.variance(u),
            variance_slope=2.0 * (form.s01 + form.s11 * u) / nominal_beta,
            slope_variance=form.s11 / nominal_beta**2,
        )

    def error_moments(self, offset: float) -> tuple[float, float]:
        r"""Mean and variance of :math:`\eta` when the command is shifted by :math:`\delta`."""
        mean = self.mean_error + (self.mean_slope - 1.0) * offset
        variance = self.variance + offset * (self.variance_slope + self.slope_variance * offset)
        return mean, max(variance, 0.0)

    def coverage(self, bound: float, direction: float) -> float:
        r""":math:`F(c) = \Pr\{|\eta| \le c\}` with the command shifted by :math:`-c\,\varsigma`."""
        mean, variance = self.error_moments(-bound * direction)
        if variance == 0.0:
            return 1.0 if abs(mean) <= bound else 0.0
        std = math.sqrt(variance)
        return _normal_cdf((bound - mean) / std) - _normal_cdf((-bound - mean) / std)


@dataclass(frozen=True)
class RobustBound:
    """The bound :math:`c`, the coverage :math:`F(c)` it achieves, and whether :math:`F(c) \\ge p`."""

    value: float
    coverage: float
    attained: bool


def flat_input_error_bound(
    prediction: FlatInputPrediction,
    *,
    direction: float,
    probability: float,
    max_bound: float,
) -> RobustBound:
    r"""The root :math:`c \in [0, c_{max}]` of :math:`F(c) = p` in the first doubling bracket.

    Args:
        prediction: the posterior expansion around the mean-inverting command.
        direction: :math:`\varsigma \in [-1, 1]`, the robust term is :math:`-c\,\varsigma`.
        probability: :math:`p \in (0, 1)`, e.g. :math:`\sqrt{1 - \delta}`.
        max_bound: :math:`c_{max} > 0`, returned (with ``attained=False``) if no smaller
            :math:`c` reaches :math:`p`.
    """
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must lie in (0, 1), got {probability!r}")
    if not (math.isfinite(max_bound) and max_bound > 0.0):
        raise ValueError(f"max_bound must be finite and > 0, got {max_bound!r}")
    if not -1.0 <= direction <= 1.0:
        raise ValueError(f"direction must lie in [-1, 1], got {direction!r}")
    fields = (prediction.mean_error, prediction.mean_slope, prediction.variance)
    if not all(math.isfinite(x) for x in fields):
        raise ValueError(f"prediction must be finite, got {prediction!r}")

    def excess(bound: float) -> float:
        return prediction.coverage(bound, direction) - probability

    if excess(0.0) >= 0.0:
        return RobustBound(0.0, prediction.coverage(0.0, direction), True)
    quantile = _STANDARD_NORMAL.inv_cdf(0.5 * (1.0 + probability))
    lower = 0.0
    upper = min(
        max(
            quantile * math.sqrt(max(prediction.variance, 0.0)) + abs(prediction.mean_error),
            1e-12 * max_bound,
        ),
        max_bound,
    )
    while excess(upper) < 0.0:
        if upper >= max_bound:
            return RobustBound(max_bound, prediction.coverage(max_bound, direction), False)
        lower, upper = upper, min(2.0 * upper, max_bound)
    value = brentq(excess, lower, upper, xtol=1e-12 * (1.0 + upper), rtol=4.0 * np.finfo(float).eps)
    return RobustBound(value, prediction.coverage(value, direction), True)
