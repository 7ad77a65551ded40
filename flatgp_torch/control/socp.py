r"""The probabilistic CLF stability filter (paper eqs. (17)/(20)) as an SOCP, and its solvers.

With the GP's affine form at the current flat state, :math:`\mu(u) = c_0 + c_1 u`
and :math:`\sigma^2(u) = [1, u]\,\Sigma\,[1, u]^\top`, the filter is

.. math::

    \min_{u, d}\; (\mu(u) - v_{des})^2 + \sigma^2(u) + \rho d^2
    \quad\text{s.t.}\quad
    2 w (\mu(u) - v_{nom}) + 2 |w| \beta^{1/2} \sigma(u) \le h + d, \qquad
    u_{min} \le u \le u_{max},

with :math:`w = e^\top P B`, :math:`h = e^\top (S - c_3 P) e` from :mod:`~flatgp_torch.control.clf`.
Writing :math:`\sigma(u) = \lVert R [1, u]^\top \rVert_2` with :math:`R^\top R = \Sigma` makes the
constraint a second-order cone without the paper's division by :math:`\sqrt{\gamma_5}`, which
breaks as :math:`\gamma_5 \to 0`.

Two solvers return the same :class:`FilterSolution`:

* ``method="clarabel"``: :class:`~flatgp_torch.control.clarabel.SocpFilter`, a cvxpy problem
  built once with parameters (DPP) and solved by Clarabel;
* ``method="exact"``: :class:`~flatgp_torch.control.exact_filter.ExactFilter`, the slack
  eliminated and the convex 1-D problem minimised directly, also batched by
  :func:`solve_filter_batch`.

Every default (``beta_half``, ``rho``, bounds, ``method``) is that of
:class:`~flatgp_torch.control.settings.FilterSettings`.

Statuses (``FilterSolution.status``):

* ``"optimal"``: solved (Clarabel ``Solved``, or the exact minimiser);
* ``"optimal_inaccurate"``: Clarabel stopped at reduced accuracy (``AlmostSolved``); its input is used;
* ``"optimal_retried"``, ``"optimal_inaccurate_retried"``: the same two outcomes of the retry after
  Clarabel failed with the given settings, solved with equilibration disabled (seen on ~5% of
  bounded problems with :math:`\Sigma_{11} \lesssim 10^{-10}`);
* ``"fallback:<reason>"``: no trustworthy solution; the input is the **fallback**, the closed-form
  minimiser of paper eq. (14) clipped to the bounds (0 clipped to the bounds if that is not finite).
  Reasons: ``nonfinite_input`` (NaN/inf in the data), ``no_input_effect`` (:math:`c_1^2 +
  \Sigma_{11} = 0`: the GP predicts no effect of :math:`u`, every input is optimal),
  ``solver_error`` (Clarabel raised), ``nonfinite_solution``, ``no_convergence`` (exact solver's
  iteration limit), or the cvxpy status Clarabel ended with (e.g. ``fallback:user_limit``).
  ``d`` is then the slack the fallback input needs (NaN if the data are not finite).

A fallback never raises: the control loop counts statuses starting with ``"fallback"``. Only
malformed arguments (shapes, bounds, ``beta_half``, ``rho``, ``method``) raise ``ValueError``.
:math:`\Sigma` is symmetrised, projected onto the PSD cone and factored in closed form
(:func:`~flatgp_torch.control.filter_coefficients.sqrt_factor_2x2`) before either solver sees it.

Example:
    >>> from flatgp_torch.control import lqr_clf
    >>> clf = lqr_clf(3, Q=[20.0, 15.0, 5.0], R=0.1)
    >>> e = np.array([0.5, 0.0, 0.0])
    >>> c, Sigma = np.array([0.3, 7.0]), np.array([[0.02, 0.001], [0.001, 0.01]])
    >>> v_nom = float(clf.v_nominal(e, v_ref=0.0))
    >>> v_des = v_nom + 20.0  # an outer loop asking for a destabilising flat input
    >>> sol = solve_filter(c, Sigma, v_des=v_des, v_nom=v_nom, w=float(clf.w(e)),
    ...                    h=float(clf.h(e)), u_min=-15.0, u_max=15.0, method="exact")
    >>> sol.status, round(sol.u, 4), round(sol.d, 4)  # the closed form (14) would give u = 1.80
    ('optimal', -0.2013, 0.0159)
"""

from __future__ import annotations

import functools
import math
import time

import numpy as np
from numpy.typing import ArrayLike

from flatgp_torch.control.affine_form import check_single_input
from flatgp_torch.control.clarabel import SocpFilter
from flatgp_torch.control.exact_filter import CODE_OPTIMAL, EXACT_STATUS, ExactFilter, minimise
from flatgp_torch.control.filter_base import (
    FALLBACK_NONFINITE_INPUT,
    FilterSolution,
    all_finite,
    clipped_closed_form,
    filter_settings,
)
from flatgp_torch.control.filter_coefficients import (
    FilterCoefficients,
    clf_excess,
    filter_coefficients,
    flat_choice,
)
from flatgp_torch.control.settings import FilterMethod, FilterSettings

__all__ = ["ExactFilter", "FilterSolution", "SocpFilter", "solve_filter", "solve_filter_batch"]


@functools.lru_cache(maxsize=32)
def _cached_filter(settings: FilterSettings) -> SocpFilter:
    return SocpFilter(settings)


def solve_filter(
    c: ArrayLike,
    Sigma: ArrayLike,
    *,
    v_des: float,
    v_nom: float,
    w: float,
    h: float,
    u_min: float | None = None,
    u_max: float | None = None,
    beta_half: float | None = None,
    rho: float | None = None,
    method: FilterMethod | None = None,
    settings: FilterSettings | None = None,
) -> FilterSolution:
    r"""Solve the stability filter for one flat state (see the module docstring).

    Args:
        c: ``(2,)`` mean coefficients, :math:`\mu(u) = c_0 + c_1 u` (:math:`\gamma_1, \gamma_2`).
        Sigma: ``(2, 2)`` PSD variance form, :math:`\sigma^2(u) = [1, u] \Sigma [1, u]^\top`
            (:math:`\Sigma = [[\gamma_3, \gamma_4 / 2], [\gamma_4 / 2, \gamma_5]]`).
        v_des: desired flat input (outer-loop linear controller).
        v_nom: nominal flat input :math:`v_{ref} - K e` of the CLF.
        w: :math:`e^\top P B`.
        h: :math:`e^\top (S - c_3 P) e`.
        u_min, u_max, beta_half, rho, method: overrides of ``settings`` (``None``: keep; the
            defaults are those of :class:`~flatgp_torch.control.settings.FilterSettings`).
            ``method="clarabel"``: a :class:`SocpFilter` cached per settings, default Clarabel
            settings, not thread-safe; ``"exact"``: :class:`ExactFilter` (no cvxpy).
        settings: the filter settings (default ``FilterSettings()``).

    Every call validates the settings; a control loop builds an :class:`ExactFilter` or
    :class:`SocpFilter` once instead.

    Several flat outputs or inputs (``c`` of shape ``(p, m+1)`` with ``p > 1`` or ``m > 1``;
    ``Sigma`` ``(p, m+1, m+1)``; ``v_des``, ``v_nom``, ``w`` of shape ``(p,)``; ``u_min``,
    ``u_max`` of shape ``(m,)``) go to
    :func:`~flatgp_torch.control.multi_input_filter.solve_multi_input_filter` (DESIGN contract of
    the multi-input filter): ``"exact"`` there is its direct Clarabel path, ``"clarabel"`` the
    cvxpy problem.
    """
    if np.ndim(c) != 1 or np.shape(c)[-1] != 2:
        return _solve_multi_input(c, Sigma, v_des, v_nom, w, h, u_min, u_max, beta_half, rho,
                                  method, settings)  # fmt: skip
    resolved = filter_settings(
        settings, u_min=u_min, u_max=u_max, beta_half=beta_half, rho=rho, method=method
    )
    data = {"v_des": v_des, "v_nom": v_nom, "w": w, "h": h}
    if resolved.method == "clarabel":
        return _cached_filter(resolved).solve(c, Sigma, **data)
    return ExactFilter(resolved).solve(c, Sigma, **data)


def _solve_multi_input(
    c: ArrayLike,
    Sigma: ArrayLike,
    v_des: ArrayLike,
    v_nom: ArrayLike,
    w: ArrayLike,
    h: float,
    u_min: ArrayLike | None,
    u_max: ArrayLike | None,
    beta_half: float | None,
    rho: float | None,
    method: FilterMethod | None,
    settings: FilterSettings | None,
) -> FilterSolution:
    """:func:`solve_filter` for ``p > 1`` outputs or ``m > 1`` inputs (bounds per input)."""
    from flatgp_torch.control.multi_input_filter import solve_multi_input_filter

    base = settings or FilterSettings()
    resolved_method = base.method if method is None else method
    return solve_multi_input_filter(
        c, Sigma, v_des=v_des, v_nom=v_nom, w=w, h=h, u_min=u_min, u_max=u_max,
        beta_half=base.beta_half if beta_half is None else beta_half,
        rho=base.rho if rho is None else rho,
        method="direct" if resolved_method == "exact" else resolved_method,
    )  # fmt: skip


def solve_filter_batch(
    c: ArrayLike,
    Sigma: ArrayLike,
    *,
    v_des: ArrayLike,
    v_nom: ArrayLike,
    w: ArrayLike,
    h: ArrayLike,
    u_min: ArrayLike = -math.inf,
    u_max: ArrayLike = math.inf,
    beta_half: float | None = None,
    rho: float | None = None,
) -> FilterSolution:
    r"""Solve ``B`` filters at once with the exact method, vectorised in numpy.

    ``c`` is ``(B, 2)``, ``Sigma`` ``(B, 2, 2)``; ``v_des``, ``v_nom``, ``w``, ``h``, ``u_min``,
    ``u_max`` broadcast to ``(B,)``; ``beta_half`` and ``rho`` default to those of
    :class:`~flatgp_torch.control.settings.FilterSettings`. Returns a :class:`FilterSolution` of
    ``(B,)`` arrays and a tuple of ``B`` statuses, with the same fallbacks as :func:`solve_filter`.
    """
    start = time.perf_counter()
    settings = filter_settings(beta_half=beta_half, rho=rho)
    c, sigma = check_single_input(c, Sigma, batched=True)
    shape = (c.shape[0],)
    try:
        v_des, v_nom, w, h, u_min, u_max = (
            np.broadcast_to(np.asarray(x, dtype=np.float64), shape)
            for x in (v_des, v_nom, w, h, u_min, u_max)
        )
    except ValueError as error:
        raise ValueError(f"v_des, v_nom, w, h, u_min, u_max must broadcast to {shape}") from error
    if not np.all(u_min <= u_max):  # also False for NaN
        raise ValueError(f"u_min must be <= u_max and not NaN, got u_min={u_min}, u_max={u_max}")
    coef = filter_coefficients(
        c[:, 0], c[:, 1], sigma[:, 0, 0], 0.5 * (sigma[:, 0, 1] + sigma[:, 1, 0]), sigma[:, 1, 1],
        v_des=v_des, v_nom=v_nom, w=w, h=h, beta_half=settings.beta_half, rho=settings.rho, xp=np,
    )  # fmt: skip
    finite = all_finite(coef, np)
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        fallback_u = clipped_closed_form(coef, u_min, u_max, np)
        fallback_d = np.maximum(clf_excess(coef, fallback_u, np), 0.0)
        usable = FilterCoefficients(*(np.where(finite, x, 1.0) if np.ndim(x) else x for x in coef))
        u, d, code = minimise(usable, u_min, u_max, np)
        chosen = flat_choice(usable, u, u_min, u_max, np)
        d = np.where(chosen != u, np.maximum(clf_excess(usable, chosen, np), 0.0), d)
        u = chosen
    use_fallback = ~finite | (code != CODE_OPTIMAL)
    u = np.where(use_fallback, fallback_u, u)
    d = np.where(finite, np.where(use_fallback, fallback_d, d), np.nan)
    labels = tuple(
        EXACT_STATUS[c] if ok else FALLBACK_NONFINITE_INPUT
        for c, ok in zip(code.tolist(), finite.tolist(), strict=True)
    )
    return FilterSolution(u, d, labels, time.perf_counter() - start)
