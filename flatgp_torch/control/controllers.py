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

**Several inputs and flat outputs** (:math:`m > 1` or :math:`p > 1`, see
:mod:`~flatgp_torch.control.controller_base`): ``nominal_lqr``, ``closed_form``,
``constrained_qp`` and ``socp`` generalise with :math:`v_{des} = v_{nom} \in \mathbb R^p` per
output and :math:`u \in \mathbb R^m`; ``v_des`` and ``saturated`` become arrays. The two robust
LQRs are defined for one input and one output only and refuse other plants (ValueError).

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
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from flatgp_torch.control.box_qp import box_qp
from flatgp_torch.control.chance_constraints import (
    ChanceConstraint,
    FlatStateChanceConstraints,
    discretised_integrator_chains,
)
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
    least_squares_input,
    posterior_inputs,
    query_affine_form,
    query_multi_output_form,
    theorem_1,
)
from flatgp_torch.control.filter_base import filter_settings
from flatgp_torch.control.robust_inverse import InverseRobustLQR
from flatgp_torch.control.robust_lqr import RobustLQR
from flatgp_torch.control.settings import FilterMethod
from flatgp_torch.systems.base import FlatSystem, InputBounds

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

    The paper's ``nominal LQR`` (no learning; saturated under input bounds). With :math:`m = p`
    inputs and outputs it inverts the nominal decoupling matrix,

    .. math::

        u = \hat\beta(z)^{-1} \bigl(v_{des} - \hat\alpha(z)\bigr), \qquad
        v_{des} = v_{ref} - K e \in \mathbb R^p,

    (:meth:`~flatgp_torch.systems.base.FlatSystem.inverse`); a singular :math:`\hat\beta(z)` or
    flat maps undefined at :math:`z` (e.g. zero thrust of the planar quadrotor) hold the
    previous input, status ``singular_decoupling:hold``.
    """

    name: ClassVar[str] = "nominal_lqr"
    multi_input: ClassVar[bool] = True

    def __init__(
        self, nominal: FlatSystem, clf: ClfDesign, input_bounds: InputBounds = None
    ) -> None:
        nominal = check_nominal(nominal)
        super().__init__(clf, input_bounds, nominal.num_inputs)
        self.nominal = nominal
        if self.vector and nominal.flat_orders != clf.flat_orders:
            raise ValueError(
                f"the nominal model has flat orders {nominal.flat_orders}, the CLF {clf.flat_orders}"
            )
        if self.vector and nominal.num_inputs != nominal.num_outputs:
            raise ValueError(
                f"nominal_lqr inverts the decoupling matrix: it needs m = p, the nominal model "
                f"has m = {nominal.num_inputs} and p = {nominal.num_outputs}"
            )

    def decide(self, z: np.ndarray, terms: ClfTerms) -> Decision:
        if not self.vector:
            return Decision(float(self.nominal.inverse(z, terms.v_nom)), "ok")
        try:
            return Decision(self.nominal.inverse(z, terms.v_nom), "ok")
        except (np.linalg.LinAlgError, ZeroDivisionError):  # beta(z) singular, or the flat maps
            return Decision(math.nan, "singular_decoupling")


class ClosedForm(Controller):
    r"""Theorem 1: the minimiser of :math:`\mathbb E[(\psi(z, u) - v_{des})^2]`, eq. (14),

    .. math::

        u = \frac{\gamma_2 v_{des} - \gamma_1 \gamma_2 - \tfrac12 \gamma_4}
                 {\gamma_2^2 + \gamma_5},

    clipped to the input bounds when they are set. With one input the clipped closed form *is*
    the bound-constrained minimiser of (14), so it equals :class:`ConstrainedQP`.

    With :math:`m > 1` inputs or :math:`p > 1` outputs: the unconstrained minimiser of
    :math:`\sum_i (c_i \cdot [1, u] - v_{des,i})^2 + \sum_i [1, u]^\top \Sigma_i [1, u]`, an
    ``m x m`` linear solve (:func:`~flatgp_torch.control.controller_base.least_squares_input`),
    clipped channel by channel (no longer the box-constrained minimiser: that is
    :class:`ConstrainedQP`).
    """

    name: ClassVar[str] = "closed_form"
    multi_input: ClassVar[bool] = True

    def __init__(
        self, posterior: Posterior, clf: ClfDesign, input_bounds: InputBounds = None
    ) -> None:
        posterior = check_posterior(posterior)
        super().__init__(clf, input_bounds, posterior_inputs(posterior, clf))
        self.posterior = posterior

    def decide(self, z: np.ndarray, terms: ClfTerms) -> Decision:
        if self.vector:
            form = query_multi_output_form(self.posterior, z, self.clf.p, self.num_inputs)
            if form is None:
                return Decision(math.nan, "nonfinite_posterior")
            return least_squares_input(form, terms.v_nom)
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

    With :math:`m > 1` inputs or :math:`p > 1` outputs the objective is
    :math:`u^\top H u + g^\top u` of
    :meth:`~flatgp_torch.control.affine_form.AffineForm.tracking_objective` on the box:
    ``method="exact"`` solves it exactly by enumerating the active sets
    (:func:`~flatgp_torch.control.box_qp.box_qp`); ``method="clarabel"`` solves it with the
    multi-input filter's cvxpy + Clarabel problem
    (:class:`~flatgp_torch.control.multi_input_filter.MultiInputFilter`) whose CLF row is
    switched off (:math:`w = 0`, :math:`h = 1`: the row reads :math:`-1 \le d`, the slack stays
    0), so the two methods solve the same QP; its fallbacks are flagged.
    """

    name: ClassVar[str] = "constrained_qp"
    multi_input: ClassVar[bool] = True

    def __init__(
        self,
        posterior: Posterior,
        clf: ClfDesign,
        input_bounds: InputBounds,
        method: FilterMethod | None = None,
    ) -> None:
        posterior = check_posterior(posterior)
        super().__init__(clf, input_bounds, posterior_inputs(posterior, clf))
        self.posterior = posterior
        self.method = check_method(method)
        if self.vector and self.method == "clarabel":
            from flatgp_torch.control.multi_input_filter import MultiInputFilter

            self._qp = MultiInputFilter(
                clf.p, self.num_inputs, u_min=self.u_min, u_max=self.u_max, method="clarabel"
            )
        elif self.method == "clarabel":
            from flatgp_torch.control.clarabel import BoundedQuadratic

            self._qp = BoundedQuadratic(self.u_min, self.u_max)

    def _decide_vector(self, z: np.ndarray, terms: ClfTerms) -> Decision:
        form = query_multi_output_form(self.posterior, z, self.clf.p, self.num_inputs)
        if form is None:
            return Decision(math.nan, "nonfinite_posterior")
        hessian, gradient = form.tracking_objective(terms.v_nom)
        if not np.trace(hessian) > 0.0:
            return Decision(math.nan, "no_input_effect")
        if self.method == "exact":
            return Decision(box_qp(hessian, gradient, self.u_min, self.u_max), "optimal")
        off = np.zeros(self.clf.p)
        solution = self._qp.solve(
            form.c, form.Sigma, v_des=terms.v_nom, v_nom=terms.v_nom, w=off, h=1.0
        )
        return Decision(solution.u, solution.status, fallback=solution.fallback)

    def decide(self, z: np.ndarray, terms: ClfTerms) -> Decision:
        if self.vector:
            return self._decide_vector(z, terms)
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

    With :math:`m > 1` inputs or :math:`p > 1` outputs, or with ``state_constraints``, the
    filter is the multi-input one of DESIGN §5 with :math:`v_{des} = v_{nom} \in \mathbb R^p`,
    :math:`w = B^\top P e` and the flat-state chance constraints
    (:class:`~flatgp_torch.control.multi_input_filter.MultiInputFilter`): ``method="exact"`` maps
    to its ``"direct"`` fast path (the exact free-minimiser shortcut, else Clarabel's own API on
    a persistent problem), ``method="clarabel"`` to its cvxpy + Clarabel reference. Each entry
    of ``state_constraints`` is a :class:`~flatgp_torch.control.chance_constraints.ChanceConstraint`
    or its mapping (``a``, ``b``, ``epsilon``, optional ``slack_weight``) on the flat state one
    control step ahead, :math:`z^+ = A_d z + B_d v` over ``control_dt`` (then required); the
    diagnostics add ``chance_slacks``, the ``(J,)`` slacks :math:`s_j` the returned input needs
    (0: the constraint holds with its probability under the GP).
    """

    name: ClassVar[str] = "socp"
    multi_input: ClassVar[bool] = True

    def __init__(
        self,
        posterior: Posterior,
        clf: ClfDesign,
        input_bounds: InputBounds = None,
        beta_half: float | None = None,
        rho: float | None = None,
        method: FilterMethod | None = None,
        state_constraints: Sequence[ChanceConstraint | Mapping[str, Any]] | None = None,
        control_dt: float | None = None,
    ) -> None:
        posterior = check_posterior(posterior)
        super().__init__(clf, input_bounds, posterior_inputs(posterior, clf))
        self.posterior = posterior
        self.method = check_method(method)
        self.chance = _chance_constraints(state_constraints, clf, control_dt)
        self._multi = self.vector or self.chance is not None
        if self._multi:
            from flatgp_torch.control.multi_input_filter import MultiInputFilter

            settings = filter_settings(beta_half=beta_half, rho=rho, method=self.method)
            self._filter = MultiInputFilter(
                clf.p, self.num_inputs, u_min=self.u_min, u_max=self.u_max,
                beta_half=settings.beta_half, rho=settings.rho, chance=self.chance,
                method="direct" if self.method == "exact" else "clarabel",
            )  # fmt: skip
        else:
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

    def _decide_multi(self, z: np.ndarray, terms: ClfTerms) -> Decision:
        form = query_multi_output_form(self.posterior, z, self.clf.p, self.num_inputs)
        if form is None:
            return Decision(math.nan, "nonfinite_posterior")
        solution = self._filter.solve(
            form.c, form.Sigma, v_des=terms.v_nom, v_nom=terms.v_nom, w=terms.w, h=terms.h,
            z=None if self.chance is None else z,
        )  # fmt: skip
        u = solution.u if self.vector else float(solution.u[0])
        extras: Diagnostics | None = None
        if self.chance is not None:
            extras = {"chance_slacks": solution.chance_slacks}
        return Decision(u, solution.status, solution.d, solution.fallback, extras)

    def decide(self, z: np.ndarray, terms: ClfTerms) -> Decision:
        if self._multi:
            return self._decide_multi(z, terms)
        form = query_affine_form(self.posterior, z)
        if form is None:
            return Decision(math.nan, "nonfinite_posterior")
        v_nom = terms.v_nom
        solution = self._filter.solve_form(form, v_des=v_nom, v_nom=v_nom, w=terms.w, h=terms.h)
        return Decision(solution.u, solution.status, solution.d, solution.fallback)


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


def _chance_constraints(
    specs: Sequence[ChanceConstraint | Mapping[str, Any]] | None,
    clf: ClfDesign,
    control_dt: float | None,
) -> FlatStateChanceConstraints | None:
    """The flat-state chance constraints of ``specs`` one ``control_dt`` ahead (None if none)."""
    if not specs:
        return None
    if control_dt is None:
        raise ValueError("state_constraints need control_dt (the step the constraints look ahead)")
    constraints = tuple(
        spec if isinstance(spec, ChanceConstraint) else ChanceConstraint.from_mapping(spec)
        for spec in specs
    )
    a_d, b_d = discretised_integrator_chains(
        clf.flat_orders, check_positive("control_dt", control_dt)
    )
    return FlatStateChanceConstraints(a_d, b_d, constraints)


def make_controller(
    name: str,
    *,
    clf: ClfDesign,
    nominal: FlatSystem | None,
    posterior: Posterior | None,
    input_bounds: InputBounds = None,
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
    cls.check_dimensions(1 if nominal is None else nominal.num_inputs, clf.p)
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
