r"""The tracking controllers compared in the paper, behind one interface.

Every controller tracks a reference :math:`(z_{ref}(t), v_{ref}(t))` of a flat system with the
LQR outer loop of a :class:`~flatgp_torch.control.clf.ClfDesign`,

.. math::

    e = z - z_{ref}, \qquad v_{des} = v_{nom} = v_{ref} - K e \quad \text{(paper eq. (6))},

and differs in how it turns :math:`v_{des}` into the plant input :math:`u`:

==================  ======================================================================
``nominal_lqr``     :math:`u = \hat\psi^{-1}(z, v_{des})` with the nominal model.
``closed_form``     Theorem 1: the unconstrained minimiser of (14), clipped to the bounds.
``constrained_qp``  (14) subject to :math:`u_{min} \le u \le u_{max}`.
``socp``            the stability filter (17)/(20), :func:`~flatgp_torch.control.solve_filter`.
``robust_lqr``      Greeff & Schoellig (L-CSS 2021) as its authors built it: an inverse GP
                    and a ratio-of-Gaussians bound, :mod:`.robust_inverse`.
``robust_lqr_exact`` this project's variant of [5] on the forward posterior: the exact
                    Gaussian bound of :mod:`.robust`.
==================  ======================================================================

The learning controllers read the GP posterior only through ``affine_form(z)``:
:math:`\mathrm{mean}(u) = c_0 + c_1 u = \gamma_1 + \gamma_2 u`,
:math:`\mathrm{var}(u) = [1, u]\,\Sigma\,[1, u]^\top = \gamma_3 + \gamma_4 u + \gamma_5 u^2`.

**Loop safety.** :meth:`Controller.compute` never raises on numerical trouble: a non-finite
posterior output or decision, or a solver failure, makes the controller hold its previous input
(zero after :meth:`Controller.reset`), with ``fallback=True`` in the diagnostics and
:attr:`Controller.fallback_count` incremented. Every returned input is clipped to the bounds.

**Diagnostics** (one dict per step): ``solve_time_s`` (``perf_counter`` around the decision —
error, outer loop, posterior query, solve — excluding the reference evaluation), ``status``,
``slack`` (the filter's :math:`d`; 0 for the others), ``fallback``, ``v_des``, ``saturated``
(the input lies on a bound), plus controller-specific entries.

Example:
    >>> from flatgp_torch.control import lqr_clf, make_controller
    >>> clf = lqr_clf(3, Q=[20.0, 15.0, 5.0], R=0.1)
    >>> ctrl = make_controller("socp", clf=clf, nominal=None, posterior=posterior,
    ...                        input_bounds=(-15.0, 15.0), method="exact")   # doctest: +SKIP
    >>> u, info = ctrl.compute(0.0, z_hat, reference)                        # doctest: +SKIP
"""

from __future__ import annotations

import inspect
import math
from typing import Any, ClassVar

import numpy as np

from flatgp_torch.control.clf import ClfDesign, ClfTerms
from flatgp_torch.control.controller_base import (
    Controller,
    Decision,
    Diagnostics,
    Posterior,
    check_method,
    check_nominal,
    check_positive,
    check_posterior,
    query_affine_form,
    theorem_1,
)
from flatgp_torch.control.filter_base import filter_settings
from flatgp_torch.control.robust import FlatInputPrediction, flat_input_error_bound
from flatgp_torch.control.robust_inverse import InverseRobustLQR
from flatgp_torch.control.settings import FilterMethod
from flatgp_torch.systems.base import FlatSystem

__all__ = [
    "CONTROLLERS",
    "ClosedForm",
    "ConstrainedQP",
    "Controller",
    "NominalLQR",
    "Posterior",
    "RobustLQR",
    "SocpController",
    "make_controller",
]


class NominalLQR(Controller):
    r"""Feedback linearisation with the nominal model: :math:`u = \hat\psi^{-1}(z, v_{des})`.

    The paper's ``nominal LQR`` (no learning; saturated under input bounds).
    """

    name: ClassVar[str] = "nominal_lqr"

    def __init__(
        self, nominal: FlatSystem, clf: ClfDesign, input_bounds: tuple[float, float] | None = None
    ) -> None:
        super().__init__(clf, input_bounds)
        self.nominal = check_nominal(nominal)

    def decide(self, z: np.ndarray, terms: ClfTerms) -> Decision:
        return Decision(float(self.nominal.inverse(z, terms.v_nom)), "ok")


class ClosedForm(Controller):
    r"""Theorem 1: the minimiser of :math:`\mathbb E[(\psi(z, u) - v_{des})^2]`, eq. (14),

    .. math::

        u = \frac{\gamma_2 v_{des} - \gamma_1 \gamma_2 - \tfrac12 \gamma_4}
                 {\gamma_2^2 + \gamma_5},

    clipped to the input bounds when they are set. With one input the clipped closed form *is*
    the bound-constrained minimiser of (14), so it equals :class:`ConstrainedQP`.
    """

    name: ClassVar[str] = "closed_form"

    def __init__(
        self, posterior: Posterior, clf: ClfDesign, input_bounds: tuple[float, float] | None = None
    ) -> None:
        super().__init__(clf, input_bounds)
        self.posterior = check_posterior(posterior)

    def decide(self, z: np.ndarray, terms: ClfTerms) -> Decision:
        form = query_affine_form(self.posterior, z)
        if form is None:
            return Decision(math.nan, "nonfinite_posterior")
        return theorem_1(form, terms.v_nom)


class ConstrainedQP(Controller):
    r"""Objective (14) subject to the input bounds: :math:`\min_u a u^2 + b u`,
    :math:`u_{min} \le u \le u_{max}`, :math:`a = \gamma_2^2 + \gamma_5`,
    :math:`b = 2\gamma_1\gamma_2 - 2\gamma_2 v_{des} + \gamma_4`.

    ``method="exact"`` clips the closed form of Theorem 1 (the exact minimiser for one input);
    ``method="clarabel"`` solves a cvxpy problem built once with parameters
    (DPP, :math:`a` declared nonnegative) by Clarabel. A Clarabel failure falls back to the exact
    solution, flagged. ``input_bounds=None`` leaves the problem unconstrained (Theorem 1).
    """

    name: ClassVar[str] = "constrained_qp"

    def __init__(
        self,
        posterior: Posterior,
        clf: ClfDesign,
        input_bounds: tuple[float, float] | None,
        method: FilterMethod | None = None,
    ) -> None:
        super().__init__(clf, input_bounds)
        self.posterior = check_posterior(posterior)
        self.method = check_method(method)
        if self.method == "clarabel":
            from flatgp_torch.control.clarabel import BoundedQuadratic

            self._qp = BoundedQuadratic(self.u_min, self.u_max)

    def decide(self, z: np.ndarray, terms: ClfTerms) -> Decision:
        form = query_affine_form(self.posterior, z)
        if form is None:
            return Decision(math.nan, "nonfinite_posterior")
        exact = theorem_1(form, terms.v_nom)
        if self.method == "exact" or not math.isfinite(exact.u):
            return exact
        clipped = min(max(exact.u, self.u_min), self.u_max)
        u, status = self._qp.solve(*form.objective_14(terms.v_nom))
        if u is None:
            return Decision(clipped, f"fallback:{status}", fallback=True)
        return Decision(u, status)


class SocpController(Controller):
    r"""The probabilistic stability filter (17)/(20) of the paper,

    .. math::

        \min_{u, d}\ (\mathrm{mean}(u) - v_{des})^2 + \mathrm{var}(u) + \rho d^2
        \ \ \text{s.t.}\ \ 2 w (\mathrm{mean}(u) - v_{nom}) + 2 |w| \beta^{1/2}
        \sqrt{\mathrm{var}(u)} \le h + d, \quad u_{min} \le u \le u_{max},

    with :math:`v_{des} = v_{nom} = v_{ref} - K e`, :math:`w = e^\top P B`,
    :math:`h = e^\top (S - c_3 P) e`, solved by :func:`~flatgp_torch.control.solve_filter`
    (``method="exact"``) or a persistent :class:`~flatgp_torch.control.SocpFilter` (cvxpy +
    Clarabel, ``method="clarabel"``), which validate ``beta_half`` :math:`\ge 0` (0 is the
    certainty-equivalent filter) and ``rho`` :math:`> 0`. The slack :math:`d` is reported as
    ``slack``.
    """

    name: ClassVar[str] = "socp"

    def __init__(
        self,
        posterior: Posterior,
        clf: ClfDesign,
        input_bounds: tuple[float, float] | None = None,
        beta_half: float | None = None,
        rho: float | None = None,
        method: FilterMethod | None = None,
    ) -> None:
        super().__init__(clf, input_bounds)
        self.posterior = check_posterior(posterior)
        self.method = check_method(method)
        settings = filter_settings(
            u_min=self.u_min, u_max=self.u_max, beta_half=beta_half, rho=rho, method=self.method
        )
        if self.method == "clarabel":
            from flatgp_torch.control.clarabel import SocpFilter as solver
        else:
            from flatgp_torch.control.exact_filter import ExactFilter as solver
        self._filter = solver(settings)
        self.settings = settings
        self.beta_half, self.rho = settings.beta_half, settings.rho

    def decide(self, z: np.ndarray, terms: ClfTerms) -> Decision:
        form = query_affine_form(self.posterior, z)
        if form is None:
            return Decision(math.nan, "nonfinite_posterior")
        v_nom = terms.v_nom
        solution = self._filter.solve_form(form, v_des=v_nom, v_nom=v_nom, w=terms.w, h=terms.h)
        return Decision(solution.u, solution.status, solution.d, solution.fallback)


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
    under bounds. Diagnostics add ``bound`` (:math:`c`), ``bound_coverage``, ``v_rob`` and
    ``mu``; a bound that does not reach the probability within ``max_bound`` is used at
    ``max_bound`` and flagged as a fallback.
    """

    name: ClassVar[str] = "robust_lqr_exact"

    def __init__(
        self,
        posterior: Posterior,
        nominal: FlatSystem,
        clf: ClfDesign,
        input_bounds: tuple[float, float] | None = None,
        delta: float = 0.05,
        max_bound: float = 100.0,
        boundary_layer: float = 0.0,
    ) -> None:
        super().__init__(clf, input_bounds)
        self.posterior = check_posterior(posterior)
        self.nominal = check_nominal(nominal)
        if not 0.0 < delta < 1.0:
            raise ValueError(f"delta must lie in (0, 1), got {delta!r}")
        self.delta = float(delta)
        self.probability = math.sqrt(1.0 - self.delta)
        self.max_bound = check_positive("max_bound", max_bound)
        if not (math.isfinite(boundary_layer) and boundary_layer >= 0.0):
            raise ValueError(f"boundary_layer must be finite and >= 0, got {boundary_layer!r}")
        self.boundary_layer = float(boundary_layer)

    def _direction(self, w: float) -> float:
        if self.boundary_layer > 0.0:
            return min(max(w / self.boundary_layer, -1.0), 1.0)
        return float(np.sign(w))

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
        direction = self._direction(terms.w)
        bound = flat_input_error_bound(
            prediction, direction=direction, probability=self.probability, max_bound=self.max_bound
        )
        v_rob = -bound.value * direction
        v = v_des + mu + v_rob
        extras: Diagnostics = {
            "bound": bound.value,
            "bound_coverage": bound.coverage,
            "v_rob": v_rob,
            "mu": mu,
        }
        status = "ok" if bound.attained else "bound_not_attained"
        return Decision(
            float(self.nominal.inverse(z, v)), status, fallback=not bound.attained, extras=extras
        )


CONTROLLERS: dict[str, type[Controller]] = {
    cls.name: cls
    for cls in (
        NominalLQR,
        ClosedForm,
        ConstrainedQP,
        SocpController,
        InverseRobustLQR,
        RobustLQR,
    )
}

_COMPONENTS = ("posterior", "nominal", "clf", "input_bounds")


def make_controller(
    name: str,
    *,
    clf: ClfDesign,
    nominal: FlatSystem | None,
    posterior: Posterior | None,
    input_bounds: tuple[float, float] | None = None,
    **params: Any,
) -> Controller:
    """Build the controller registered as ``name`` (see :data:`CONTROLLERS`).

    The components a controller needs are taken from ``clf``, ``nominal``, ``posterior`` and
    ``input_bounds``; ``params`` are its tuning parameters (e.g. ``method``, ``beta_half``,
    ``rho``, ``delta``). Unknown names or parameters, and missing components, raise ValueError.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; valid: {sorted(CONTROLLERS)}")
    cls = CONTROLLERS[name]
    signature = inspect.signature(cls.__init__)
    tunable = [p for p in signature.parameters if p not in ("self", *_COMPONENTS)]
    unknown = sorted(set(params) - set(tunable))
    if unknown:
        raise ValueError(
            f"unknown parameter(s) {unknown} for controller {name!r}; valid: {tunable}"
        )
    components = {
        "posterior": posterior,
        "nominal": nominal,
        "clf": clf,
        "input_bounds": input_bounds,
    }
    kwargs = {k: v for k, v in components.items() if k in signature.parameters}
    for component in ("posterior", "nominal"):
        if component in kwargs and kwargs[component] is None:
            raise ValueError(f"controller {name!r} needs a {component}, got None")
    return cls(**kwargs, **params)
