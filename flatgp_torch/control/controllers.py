r"""The five tracking controllers compared in the paper, behind one interface.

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
``robust_lqr``      Greeff & Schoellig (L-CSS 2021), bound in :mod:`.robust`.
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

import abc
import inspect
import math
from time import perf_counter
from typing import Any, ClassVar, NamedTuple, Protocol

import numpy as np
from numpy.typing import ArrayLike

from flatgp_torch.control.clf import ClfDesign
from flatgp_torch.control.filter_base import filter_settings
from flatgp_torch.control.robust import FlatInputPrediction, flat_input_error_bound
from flatgp_torch.control.settings import FILTER_METHODS, FilterMethod
from flatgp_torch.systems.base import FlatSystem, check_input_bounds

__all__ = [
    "CONTROLLERS",
    "ClosedForm",
    "ConstrainedQP",
    "Controller",
    "NominalLQR",
    "RobustLQR",
    "SocpController",
    "make_controller",
]

Diagnostics = dict[str, float | str | bool]

_SATURATION_RTOL = 1e-9


class Reference(Protocol):
    def flat(self, t: float, n: int) -> tuple[Any, Any]: ...


class Posterior(Protocol):
    def affine_form(self, z: Any) -> tuple[Any, Any]: ...


class AffineForm(NamedTuple):
    r"""One query of the posterior: :math:`\mathrm{mean}(u) = c_0 + c_1 u`,
    :math:`\mathrm{var}(u) = s_{00} + 2 s_{01} u + s_{11} u^2`.

    The entries as Python floats (the per-step path: no numpy call on 2-element arrays).
    """

    c0: float
    c1: float
    s00: float
    s01: float
    s11: float

    def objective_14(self, v_des: float) -> tuple[float, float]:
        r"""Coefficients :math:`(a, b)` of objective (14), :math:`a u^2 + b u`,

        .. math:: a = \gamma_2^2 + \gamma_5, \qquad b = 2 \gamma_1 \gamma_2 - 2 \gamma_2 v_{des}
            + \gamma_4 .
        """
        c1 = self.c1
        return c1 * c1 + self.s11, 2.0 * (self.c0 * c1 - c1 * v_des + self.s01)


class Decision(NamedTuple):
    """What a controller decided at one step, before the loop-safety layer."""

    u: float
    status: str
    slack: float = 0.0
    fallback: bool = False
    extras: Diagnostics | None = None


def _query(posterior: Posterior, z: np.ndarray) -> AffineForm | None:
    """The affine form at ``z`` for one input, or ``None`` if it is not finite."""
    c, sigma = posterior.affine_form(z)
    c = np.asarray(c, dtype=np.float64)
    sigma = np.asarray(sigma, dtype=np.float64)
    if c.shape != (2,) or sigma.shape != (2, 2):
        raise ValueError(
            f"posterior.affine_form(z) must return c (2,) and Sigma (2, 2) for one input, got "
            f"{c.shape} and {sigma.shape}"
        )
    (c0, c1), ((s00, s01), (s10, s11)) = c.tolist(), sigma.tolist()
    if not all(map(math.isfinite, (c0, c1, s00, s01, s10, s11))):
        return None
    return AffineForm(c0, c1, s00, 0.5 * (s01 + s10), s11)


def _theorem_1(form: AffineForm, v_des: float) -> Decision:
    r"""The unconstrained minimiser :math:`-b / 2a` of (14); NaN without input effect (:math:`a = 0`).

    The base class clips it to the bounds, which makes it the bound-constrained minimiser too: a
    1-D convex quadratic attains its constrained minimum at the projection of the unconstrained
    one.
    """
    a, b = form.objective_14(v_des)
    if not a > 0.0:
        return Decision(math.nan, "no_input_effect")
    return Decision(-b / (2.0 * a), "optimal")


def _check_posterior(posterior: Any) -> Posterior:
    if not callable(getattr(posterior, "affine_form", None)):
        raise TypeError(
            f"posterior must provide affine_form(z) -> (c, Sigma), got {type(posterior).__name__}"
        )
    return posterior


def _check_nominal(nominal: Any) -> FlatSystem:
    if not isinstance(nominal, FlatSystem):
        raise TypeError(f"nominal must be a FlatSystem, got {type(nominal).__name__}")
    return nominal


def _check_method(method: str | None) -> FilterMethod:
    """``method`` (default: that of :class:`~flatgp_torch.control.settings.FilterSettings`)."""
    resolved = filter_settings().method if method is None else method
    if resolved not in FILTER_METHODS:
        raise ValueError(f"method must be one of {list(FILTER_METHODS)}, got {resolved!r}")
    return resolved


def _check_positive(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return value


class Controller(abc.ABC):
    """Tracking controller: ``compute(t, z_hat, reference) -> (u, diagnostics)``.

    Subclasses implement :meth:`decide`; this base class owns the outer loop, the timing, the
    saturation and the fallback (hold the previous input) described in the module docstring.

    Args:
        clf: the LQR gain and CLF of the flat error dynamics.
        input_bounds: ``(u_min, u_max)`` (``±inf`` allowed) or ``None`` for unbounded.
    """

    name: ClassVar[str]

    def __init__(self, clf: ClfDesign, input_bounds: tuple[float, float] | None = None) -> None:
        if not isinstance(clf, ClfDesign):
            raise TypeError(f"clf must be a ClfDesign, got {type(clf).__name__}")
        self.clf = clf
        self.input_bounds = check_input_bounds(input_bounds)
        self.u_min, self.u_max = self.input_bounds or (-math.inf, math.inf)
        self.fallback_count = 0
        self._held_input = 0.0
        self._state_shape = (clf.n,)
        # An input within these distances of a finite bound is on it (never, for an infinite one).
        self._lower_reach, self._upper_reach = (
            _SATURATION_RTOL * (1.0 + abs(bound)) if math.isfinite(bound) else -math.inf
            for bound in (self.u_min, self.u_max)
        )

    def __repr__(self) -> str:
        return f"{type(self).__name__}(input_bounds={self.input_bounds!r})"

    def reset(self) -> None:
        """Forget the held input and the fallback count (call before a new rollout)."""
        self.fallback_count = 0
        self._held_input = 0.0

    @abc.abstractmethod
    def decide(self, z: np.ndarray, v_des: float, w: float, h: float) -> Decision:
        r"""The input for flat state ``z`` and desired flat input ``v_des``.

        ``w`` :math:`= e^\top P B` and ``h`` :math:`= e^\top (S - c_3 P) e` are the CLF terms
        of the tracking error :math:`e` (:meth:`ClfDesign.step_terms`), all finite.
        """

    def compute(
        self, t: float, z_hat: ArrayLike, reference: Reference
    ) -> tuple[float, Diagnostics]:
        """Input and diagnostics at time ``t`` for the estimated flat state ``z_hat`` (n,)."""
        z = np.asarray(z_hat, dtype=np.float64)
        if z.shape != self._state_shape:
            raise ValueError(f"z_hat must have shape {self._state_shape}, got {z.shape}")
        z_ref, v_ref = reference.flat(t, self.clf.n)
        if np.shape(z_ref) != self._state_shape:
            raise ValueError(
                f"reference z_ref must have shape {self._state_shape}, got {np.shape(z_ref)}"
            )
        start = perf_counter()
        e = z - z_ref
        if all(map(math.isfinite, e.tolist())):  # ~3x cheaper than np.isfinite(e).all() for one e
            v_des, w, h = self.clf.step_terms(e, v_ref)
        else:
            v_des = w = h = math.nan
        if math.isfinite(v_des):
            decision = self.decide(z, v_des, w, h)
        else:
            decision = Decision(math.nan, "nonfinite_state")
        u, status, fallback = decision.u, decision.status, decision.fallback
        if not math.isfinite(u):
            u, status, fallback = self._held_input, f"{status}:hold", True
        u = min(max(u, self.u_min), self.u_max)
        elapsed = perf_counter() - start
        self._held_input = u
        self.fallback_count += fallback
        diagnostics: Diagnostics = {
            "solve_time_s": elapsed,
            "status": status,
            "slack": decision.slack,
            "fallback": fallback,
            "v_des": v_des,
            "saturated": u - self.u_min <= self._lower_reach or self.u_max - u <= self._upper_reach,
        }
        if decision.extras:
            diagnostics.update(decision.extras)
        return u, diagnostics


class NominalLQR(Controller):
    r"""Feedback linearisation with the nominal model: :math:`u = \hat\psi^{-1}(z, v_{des})`.

    The paper's ``nominal LQR`` (no learning; saturated under input bounds).
    """

    name: ClassVar[str] = "nominal_lqr"

    def __init__(
        self, nominal: FlatSystem, clf: ClfDesign, input_bounds: tuple[float, float] | None = None
    ) -> None:
        super().__init__(clf, input_bounds)
        self.nominal = _check_nominal(nominal)

    def decide(self, z: np.ndarray, v_des: float, w: float, h: float) -> Decision:
        return Decision(float(self.nominal.inverse(z, v_des)), "ok")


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
        self.posterior = _check_posterior(posterior)

    def decide(self, z: np.ndarray, v_des: float, w: float, h: float) -> Decision:
        form = _query(self.posterior, z)
        if form is None:
            return Decision(math.nan, "nonfinite_posterior")
        return _theorem_1(form, v_des)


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
        self.posterior = _check_posterior(posterior)
        self.method = _check_method(method)
        if self.method == "clarabel":
            from flatgp_torch.control.clarabel import BoundedQuadratic

            self._qp = BoundedQuadratic(self.u_min, self.u_max)

    def decide(self, z: np.ndarray, v_des: float, w: float, h: float) -> Decision:
        form = _query(self.posterior, z)
        if form is None:
            return Decision(math.nan, "nonfinite_posterior")
        exact = _theorem_1(form, v_des)
        if self.method == "exact" or not math.isfinite(exact.u):
            return exact
        clipped = min(max(exact.u, self.u_min), self.u_max)
        u, status = self._qp.solve(*form.objective_14(v_des))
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
        self.posterior = _check_posterior(posterior)
        self.method = _check_method(method)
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

    def decide(self, z: np.ndarray, v_des: float, w: float, h: float) -> Decision:
        form = _query(self.posterior, z)
        if form is None:
            return Decision(math.nan, "nonfinite_posterior")
        solution = self._filter.solve_form(form, v_des=v_des, v_nom=v_des, w=w, h=h)
        return Decision(solution.u, solution.status, solution.d, solution.fallback)


class RobustLQR(Controller):
    r"""Robust LQR of Greeff & Schoellig (IEEE L-CSS 2021) on the learned posterior,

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

    name: ClassVar[str] = "robust_lqr"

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
        self.posterior = _check_posterior(posterior)
        self.nominal = _check_nominal(nominal)
        if not 0.0 < delta < 1.0:
            raise ValueError(f"delta must lie in (0, 1), got {delta!r}")
        self.delta = float(delta)
        self.probability = math.sqrt(1.0 - self.delta)
        self.max_bound = _check_positive("max_bound", max_bound)
        if not (math.isfinite(boundary_layer) and boundary_layer >= 0.0):
            raise ValueError(f"boundary_layer must be finite and >= 0, got {boundary_layer!r}")
        self.boundary_layer = float(boundary_layer)

    def _direction(self, w: float) -> float:
        if self.boundary_layer > 0.0:
            return min(max(w / self.boundary_layer, -1.0), 1.0)
        return float(np.sign(w))

    def decide(self, z: np.ndarray, v_des: float, w: float, h: float) -> Decision:
        form = _query(self.posterior, z)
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
        prediction = FlatInputPrediction.from_floats(
            form.c0, form.c1, form.s00, form.s01, form.s11,
            u=u_mean, nominal_beta=beta_hat, v_target=v_des,
        )  # fmt: skip
        direction = self._direction(w)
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
    cls.name: cls for cls in (NominalLQR, ClosedForm, ConstrainedQP, SocpController, RobustLQR)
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
