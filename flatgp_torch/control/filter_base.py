r"""What every stability-filter solver shares: :class:`FilterSolution`, its statuses, :class:`OneStepFilter`.

A :class:`OneStepFilter` is built from a :class:`~flatgp_torch.control.settings.FilterSettings`
(validated there, the single owner of the defaults) and solves one filter problem per
:meth:`OneStepFilter.solve`: the data are reduced to
:class:`~flatgp_torch.control.filter_coefficients.FilterCoefficients` on Python floats,
non-finite data fall back, and the subclass solves the finite problem. The statuses are listed
in :mod:`flatgp_torch.control.socp`.
"""

from __future__ import annotations

import abc
import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatgp_torch._array import SCALAR_MATH
from flatgp_torch.control.affine_form import AffineForm, SingleInputForm
from flatgp_torch.control.filter_coefficients import (
    INPUT_EFFECT_MIN,
    FilterCoefficients,
    clf_excess,
    filter_coefficients,
    flat_choice,
    tracking_objective,
)
from flatgp_torch.control.settings import FilterSettings

__all__ = [
    "FilterSolution",
    "OneStepFilter",
    "all_finite",
    "clipped_closed_form",
    "filter_settings",
    "slack",
]

STATUS_OPTIMAL = "optimal"
STATUS_INACCURATE = "optimal_inaccurate"
RETRIED_SUFFIX = "_retried"
FALLBACK_NONFINITE_INPUT = "fallback:nonfinite_input"
FALLBACK_NO_INPUT_EFFECT = "fallback:no_input_effect"
FALLBACK_SOLVER_ERROR = "fallback:solver_error"
FALLBACK_NONFINITE_SOLUTION = "fallback:nonfinite_solution"
FALLBACK_NO_CONVERGENCE = "fallback:no_convergence"


@dataclass(frozen=True)
class FilterSolution:
    """Result of the stability filter.

    Attributes:
        u: the input (a float; an ``(B,)`` array from :func:`solve_filter_batch`), within bounds.
        d: the CLF slack :math:`d` (0 when the probabilistic CLF condition holds).
        status: see the module docstring (a tuple of ``B`` strings for a batch).
        solve_time_s: wall time of the whole decision (data preparation, solve, fallback),
            ``time.perf_counter``; for a batch, the time of the whole batch.
    """

    u: float | NDArray[np.float64]
    d: float | NDArray[np.float64]
    status: str | tuple[str, ...]
    solve_time_s: float

    @property
    def fallback(self) -> bool | NDArray[np.bool_]:
        """Whether the fallback input was used."""
        if isinstance(self.status, str):
            return self.status.startswith("fallback")
        return np.array([s.startswith("fallback") for s in self.status], dtype=bool)


def clipped_closed_form(coef: FilterCoefficients, u_min: Any, u_max: Any, xp: Any) -> Any:
    """The closed form of eq. (14) clipped to the bounds, or 0 clipped if it is not finite (or
    :math:`q_a` is below :data:`~flatgp_torch.control.filter_coefficients.INPUT_EFFECT_MIN`)."""
    closed_form = -coef.qb / (2.0 * xp.where(coef.qa >= INPUT_EFFECT_MIN, coef.qa, math.nan))
    target = xp.where(xp.isfinite(closed_form), closed_form, 0.0)
    return xp.minimum(xp.maximum(target, u_min), u_max)


def all_finite(coef: FilterCoefficients, xp: Any) -> Any:
    finite = True
    for value in coef:
        finite = finite & xp.isfinite(value)
    return finite


def slack(coef: FilterCoefficients, u: float) -> float:
    r"""The optimal slack of input ``u``, :math:`d = \max(g(u), 0)`."""
    return max(clf_excess(coef, u, SCALAR_MATH), 0.0)


def filter_settings(settings: FilterSettings | None = None, **overrides: Any) -> FilterSettings:
    r"""``settings`` (default :class:`FilterSettings()`) with the given non-``None`` overrides.

    ``overrides`` are ``beta_half``, ``rho``, ``method`` and ``u_min`` / ``u_max`` (which
    replace ``input_bounds``, the missing one taken from ``settings``); validated by
    :class:`FilterSettings`.
    """
    base = FilterSettings() if settings is None else settings
    changes = {k: v for k, v in overrides.items() if v is not None and k not in ("u_min", "u_max")}
    u_min, u_max = overrides.get("u_min"), overrides.get("u_max")
    if u_min is not None or u_max is not None:
        changes["input_bounds"] = (
            base.u_min if u_min is None else u_min,
            base.u_max if u_max is None else u_max,
        )
    return replace(base, **changes) if changes else base


class OneStepFilter(abc.ABC):
    r"""What :class:`~flatgp_torch.control.exact_filter.ExactFilter` and
    :class:`~flatgp_torch.control.clarabel.SocpFilter` share.

    Args:
        settings: the filter settings (default :class:`FilterSettings()`); its ``method`` is
            ignored (the class is the method).
        u_min, u_max, beta_half, rho: overrides of ``settings`` (``None``: keep).

    A :meth:`solve` reduces the data to
    :class:`~flatgp_torch.control.filter_coefficients.FilterCoefficients` (Python floats), falls
    back on non-finite data and hands finite coefficients to the subclass's :meth:`_solve_finite`.
    """

    def __init__(
        self,
        settings: FilterSettings | None = None,
        *,
        u_min: float | None = None,
        u_max: float | None = None,
        beta_half: float | None = None,
        rho: float | None = None,
    ) -> None:
        self.settings = filter_settings(
            settings, u_min=u_min, u_max=u_max, beta_half=beta_half, rho=rho
        )
        self.u_min, self.u_max = self.settings.u_min, self.settings.u_max
        self.beta_half, self.rho = self.settings.beta_half, self.settings.rho

    def solve(
        self, c: ArrayLike, Sigma: ArrayLike, *, v_des: float, v_nom: float, w: float, h: float
    ) -> FilterSolution:
        r"""Solve the filter for one affine form ``c`` (2,), ``Sigma`` (2, 2); never raises on data.

        ``Sigma`` is symmetrised, :math:`\Sigma_{01} \leftarrow (\Sigma_{01} + \Sigma_{10}) / 2`.
        """
        start = time.perf_counter()
        form = AffineForm(c, Sigma).single_input()
        return self._solve(start, form, float(v_des), float(v_nom), float(w), float(h))

    def solve_form(
        self,
        form: SingleInputForm,
        *,
        v_des: float,
        v_nom: float,
        w: float,
        h: float,
    ) -> FilterSolution:
        r""":meth:`solve` for the per-step value of a controller, the affine form as floats.

        ``form`` is a :class:`~flatgp_torch.control.affine_form.SingleInputForm` (or any 5-tuple
        of ``float``); every argument must be a ``float``.
        """
        return self._solve(time.perf_counter(), form, v_des, v_nom, w, h)

    def _solve(
        self, start: float, form: SingleInputForm, v_des: float, v_nom: float, w: float, h: float
    ) -> FilterSolution:
        """The one implementation behind :meth:`solve` and :meth:`solve_form`."""
        c0, c1, s00, s01, s11 = form
        coef = filter_coefficients(
            c0, c1, s00, s01, s11, v_des=v_des, v_nom=v_nom, w=w, h=h,
            beta_half=self.beta_half, rho=self.rho, xp=SCALAR_MATH,
        )  # fmt: skip
        if not all_finite(coef, SCALAR_MATH):
            return self._fallback(coef, FALLBACK_NONFINITE_INPUT, start)
        return self._solve_finite(coef, start)

    @abc.abstractmethod
    def _solve_finite(self, coef: FilterCoefficients, start: float) -> FilterSolution:
        """The solution for finite ``coef``; ``start`` is the ``perf_counter`` at the call."""

    def _fallback(self, coef: FilterCoefficients, status: str, start: float) -> FilterSolution:
        """The clipped closed form of (14) (the clipped 0 if that tracks as well to rounding,
        :func:`~flatgp_torch.control.filter_coefficients.flat_choice`) and the slack it needs (NaN
        for non-finite data)."""
        u = float(clipped_closed_form(coef, self.u_min, self.u_max, SCALAR_MATH))
        if not all_finite(coef, SCALAR_MATH):
            return FilterSolution(u, math.nan, status, time.perf_counter() - start)
        u = flat_choice(coef, u, self.u_min, self.u_max, SCALAR_MATH, tracking_objective)
        d = slack(coef, u)
        return FilterSolution(u, d, status, time.perf_counter() - start)
