r"""The interface every tracking controller implements, and the per-step values it works with.

:class:`Controller` owns the outer loop, timing, saturation and loop safety described in
:mod:`flatgp_torch.control.controllers`, and :class:`Decision`, what a controller decided at one
step; the controllers read the posterior as a
:class:`~flatgp_torch.control.affine_form.SingleInputForm`.

**Several inputs and flat outputs.** A controller whose class sets ``multi_input = True`` also
runs a plant with :math:`m > 1` inputs or :math:`p > 1` flat outputs (the CLF's ``p``): then
:meth:`Controller.compute` returns ``u`` of shape ``(m,)``, clipped channel by channel to
``input_bounds`` (one ``(u_min, u_max)`` pair or ``None`` per input), the CLF terms ``v_nom``
and ``w`` are ``(p,)`` arrays, the posterior is read as an
:class:`~flatgp_torch.control.affine_form.AffineForm` of shapes ``(p, m + 1)`` and
``(p, m + 1, m + 1)`` (:func:`query_multi_output_form`), and the diagnostics ``v_des`` and
``saturated`` are per output and per input channel. The others refuse such a plant at
construction with a ``ValueError``.
"""

from __future__ import annotations

import abc
import math
from time import perf_counter
from typing import Any, ClassVar, NamedTuple, Protocol

import numpy as np
from numpy.typing import ArrayLike

from flatgp_torch.control.affine_form import AffineForm, SingleInputForm
from flatgp_torch.control.clf import ClfDesign, ClfTerms
from flatgp_torch.control.filter_base import filter_settings
from flatgp_torch.control.settings import FILTER_METHODS, FilterMethod
from flatgp_torch.systems.base import FlatSystem, InputBounds, check_input_bounds

__all__ = [
    "SATURATION_RTOL",
    "Controller",
    "Decision",
    "Diagnostics",
    "Posterior",
    "Reference",
    "check_method",
    "check_nominal",
    "check_positive",
    "check_posterior",
    "least_squares_input",
    "posterior_inputs",
    "query_affine_form",
    "query_multi_output_form",
    "saturation_reach",
    "theorem_1",
]

Diagnostics = dict[str, float | str | bool | np.ndarray]
FloatArray = np.ndarray

#: An input within ``SATURATION_RTOL * (1 + |b|)`` of a finite bound ``b`` lies on it
#: (:func:`saturation_reach`). Clarabel returns the optimum of an active bound within
#: 2.6e-11 to 2.6e-7 of it (300 random QPs at the +-15 deg bound of the paper; 21% of them
#: beyond 1.26e-9): with the former reach of 1e-9 (1 + |b|) the cvxpy QP of the drag-3 run
#: counted 16.6% of its steps on the bound where its exact twin counted 23.8% (session 8).
SATURATION_RTOL = 1e-6


def saturation_reach(bound: float | np.ndarray) -> float | np.ndarray:
    r"""The distance :math:`10^{-6} (1 + |b|)` within which an input lies on the finite bound
    :math:`b` (:data:`SATURATION_RTOL`); :math:`-\infty` for an infinite bound (never reached).
    Elementwise for an array of bounds."""
    if np.ndim(bound) == 0:
        value = float(bound)
        return SATURATION_RTOL * (1.0 + abs(value)) if math.isfinite(value) else -math.inf
    b = np.asarray(bound, dtype=np.float64)
    return np.where(np.isfinite(b), SATURATION_RTOL * (1.0 + np.abs(b)), -math.inf)


class Reference(Protocol):
    def flat(self, t: float, n: int) -> tuple[Any, Any]: ...


class Posterior(Protocol):
    def affine_form(self, z: Any) -> tuple[Any, Any]: ...


class Decision(NamedTuple):
    """What a controller decided at one step, before the loop-safety layer (``u`` ``(m,)`` for
    a multi-input controller)."""

    u: float | FloatArray
    status: str
    slack: float = 0.0
    fallback: bool = False
    extras: Diagnostics | None = None


def query_affine_form(posterior: Posterior, z: np.ndarray) -> SingleInputForm | None:
    """The affine form at ``z`` for one input as floats, or ``None`` if it is not finite."""
    form = posterior.affine_form(z)
    if not isinstance(form, AffineForm):  # a user's posterior may return a plain (c, Sigma)
        form = AffineForm._make(form)
    form = form.single_input()
    return form if form.is_finite() else None


def query_multi_output_form(
    posterior: Posterior, z: np.ndarray, p: int, m: int
) -> AffineForm | None:
    r"""The affine form at ``z`` as arrays ``c (p, m + 1)``, ``Sigma (p, m + 1, m + 1)`` (a
    one-output posterior's ``(m + 1,)`` gains the output axis), or ``None`` if it is not finite.

    Raises:
        ValueError: the posterior's shapes do not fit ``p`` outputs and ``m`` inputs.
    """
    c, sigma = posterior.affine_form(z)
    c, sigma = np.asarray(c, dtype=np.float64), np.asarray(sigma, dtype=np.float64)
    width = m + 1
    if c.size != p * width or sigma.size != p * width * width:
        raise ValueError(
            f"the posterior's affine form has shapes {c.shape} and {sigma.shape}, expected "
            f"{(p, width)} and {(p, width, width)} (p = {p} outputs, m = {m} inputs)"
        )
    form = AffineForm(c.reshape(p, width), sigma.reshape(p, width, width))
    return form if np.isfinite(form.c).all() and np.isfinite(form.Sigma).all() else None


def theorem_1(form: SingleInputForm, v_des: float) -> Decision:
    r"""The unconstrained minimiser :math:`-b / 2a` of (14); NaN without input effect (:math:`a = 0`).

    The base class clips it to the bounds, which makes it the bound-constrained minimiser too: a
    1-D convex quadratic attains its constrained minimum at the projection of the unconstrained
    one.
    """
    a, b = form.objective_14(v_des)
    if not a > 0.0:
        return Decision(math.nan, "no_input_effect")
    return Decision(-b / (2.0 * a), "optimal")


def check_posterior(posterior: Any) -> Posterior:
    if not callable(getattr(posterior, "affine_form", None)):
        raise TypeError(
            f"posterior must provide affine_form(z) -> (c, Sigma), got {type(posterior).__name__}"
        )
    return posterior


def posterior_inputs(posterior: Posterior, clf: ClfDesign) -> int:
    """The posterior's number of inputs ``m`` (its ``num_inputs``; 1 if it has none).

    Raises:
        ValueError: the posterior's ``num_outputs`` (if it has one) differs from the CLF's ``p``.
    """
    outputs = getattr(posterior, "num_outputs", 1)
    if outputs != clf.p:
        raise ValueError(f"the posterior has {outputs} flat outputs, the CLF p = {clf.p}")
    return int(getattr(posterior, "num_inputs", 1))


def least_squares_input(form: AffineForm, v_des: Any) -> Decision:
    r"""The unconstrained minimiser of the multi-output objective (14),

    .. math::

        u^\star = \arg\min_u \sum_i (c_i \cdot [1, u] - v_{des,i})^2
        + \sum_i [1, u]^\top \Sigma_i [1, u], \qquad 2 H u^\star = -g,

    with :math:`(H, g)` of :meth:`~flatgp_torch.control.affine_form.AffineForm.tracking_objective`:
    an ``m x m`` linear solve, the minimum-norm least-squares solution when :math:`H` is singular
    (several inputs with the same effect); NaN without any input effect (:math:`H = 0`). It is
    Theorem 1 for ``m = p = 1`` and the least-squares solution of the stacked system
    :math:`[C_u; R_{i,u}] u \approx [v_{des} - c_0; -R_{i,0}]` in general.
    """
    hessian, gradient = form.tracking_objective(v_des)
    if not np.trace(hessian) > 0.0:
        return Decision(math.nan, "no_input_effect")
    return Decision(np.linalg.lstsq(2.0 * hessian, -gradient, rcond=None)[0], "optimal")


def check_nominal(nominal: Any) -> FlatSystem:
    if not isinstance(nominal, FlatSystem):
        raise TypeError(f"nominal must be a FlatSystem, got {type(nominal).__name__}")
    return nominal


def check_method(method: str | None) -> FilterMethod:
    """``method`` (default: that of :class:`~flatgp_torch.control.settings.FilterSettings`)."""
    resolved = filter_settings().method if method is None else method
    if resolved not in FILTER_METHODS:
        raise ValueError(f"method must be one of {list(FILTER_METHODS)}, got {resolved!r}")
    return resolved


def check_positive(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return value


class Controller(abc.ABC):
    """Tracking controller: ``compute(t, z_hat, reference) -> (u, diagnostics)``.

    Subclasses implement :meth:`decide`; this base class owns the outer loop, the timing, the
    saturation and the fallback (hold the previous input) described in the module docstring.

    Args:
        clf: the LQR gain and CLF of the flat error dynamics (its ``p`` flat outputs).
        input_bounds: ``(u_min, u_max)`` (``±inf`` allowed) or ``None`` for unbounded; for
            ``num_inputs > 1`` one such pair or ``None`` per input.
        num_inputs: ``m``; a controller that is not ``multi_input`` raises ValueError for
            ``m > 1`` or ``p > 1``.
    """

    name: ClassVar[str]
    multi_input: ClassVar[bool] = False
    """Whether :meth:`decide` is defined for ``m > 1`` inputs or ``p > 1`` flat outputs."""

    def __init__(
        self, clf: ClfDesign, input_bounds: InputBounds = None, num_inputs: int = 1
    ) -> None:
        if not isinstance(clf, ClfDesign):
            raise TypeError(f"clf must be a ClfDesign, got {type(clf).__name__}")
        if isinstance(num_inputs, bool) or not isinstance(num_inputs, (int, np.integer)):
            raise ValueError(f"num_inputs must be a positive integer, got {num_inputs!r}")
        if num_inputs < 1:
            raise ValueError(f"num_inputs must be a positive integer, got {num_inputs!r}")
        self.clf = clf
        self.num_inputs = int(num_inputs)
        self.vector = self.num_inputs > 1 or clf.p > 1
        self.check_dimensions(self.num_inputs, clf.p)
        self.fallback_count = 0
        self._state_shape = (clf.n,)
        if self.vector:
            self._init_vector_bounds(input_bounds)
            return
        self.input_bounds = check_input_bounds(input_bounds)
        self.u_min, self.u_max = self.input_bounds or (-math.inf, math.inf)
        self._held_input = 0.0
        # An input within these distances of a finite bound is on it (never, for an infinite one).
        self._lower_reach, self._upper_reach = map(saturation_reach, (self.u_min, self.u_max))

    @classmethod
    def check_dimensions(cls, num_inputs: int, num_outputs: int) -> None:
        """Raise ValueError unless the controller is defined for ``m`` inputs and ``p`` outputs."""
        if (num_inputs > 1 or num_outputs > 1) and not cls.multi_input:
            raise ValueError(
                f"controller {cls.name!r} supports one input and one flat output only "
                f"(m = p = 1; see its docstring for why), got m = {num_inputs} and p = {num_outputs}"
            )

    def _init_vector_bounds(self, input_bounds: InputBounds) -> None:
        """``(m,)`` bound arrays and saturation reaches (one input of a p > 1 plant: one pair)."""
        m = self.num_inputs
        pairs = check_input_bounds(input_bounds, m)
        if pairs is None:
            pairs = ((-math.inf, math.inf),) * m
        elif m == 1:
            pairs = (pairs,)
        self.input_bounds = None if input_bounds is None else (pairs[0] if m == 1 else pairs)
        bounds = np.array(pairs, dtype=np.float64).reshape(m, 2)
        self.u_min, self.u_max = bounds[:, 0].copy(), bounds[:, 1].copy()
        self._held_input = np.zeros(m)
        self._lower_reach, self._upper_reach = map(saturation_reach, (self.u_min, self.u_max))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(input_bounds={self.input_bounds!r})"

    def reset(self) -> None:
        """Forget the held input and the fallback count (call before a new rollout)."""
        self.fallback_count = 0
        self._held_input = np.zeros(self.num_inputs) if self.vector else 0.0

    @abc.abstractmethod
    def decide(self, z: np.ndarray, terms: ClfTerms) -> Decision:
        r"""The input for flat state ``z`` given the CLF's :class:`~flatgp_torch.control.clf.ClfTerms`.

        The desired flat input is ``terms.v_nom`` (:math:`v_{des} = v_{nom}`); all terms are finite.
        """

    def compute(
        self, t: float, z_hat: ArrayLike, reference: Reference
    ) -> tuple[float | FloatArray, Diagnostics]:
        """Input and diagnostics at time ``t`` for the estimated flat state ``z_hat`` (n,)."""
        if self.vector:
            return self._compute_vector(t, z_hat, reference)
        z, z_ref, v_ref = self._states(t, z_hat, reference, self.clf.n)
        start = perf_counter()
        e = z - z_ref
        terms = None
        if all(map(math.isfinite, e.tolist())):  # ~3x cheaper than np.isfinite(e).all() for one e
            terms = self.clf.terms(e, v_ref)
        if terms is not None and math.isfinite(terms.v_nom):
            decision = self.decide(z, terms)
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
            "v_des": math.nan if terms is None else terms.v_nom,
            "saturated": u - self.u_min <= self._lower_reach or self.u_max - u <= self._upper_reach,
        }
        if decision.extras:
            diagnostics.update(decision.extras)
        return u, diagnostics

    def _states(
        self, t: float, z_hat: ArrayLike, reference: Reference, orders: Any
    ) -> tuple[FloatArray, Any, Any]:
        """``z_hat`` as an array and the reference's ``(z_ref, v_ref)`` of ``orders``, shapes checked."""
        z = np.asarray(z_hat, dtype=np.float64)
        if z.shape != self._state_shape:
            raise ValueError(f"z_hat must have shape {self._state_shape}, got {z.shape}")
        z_ref, v_ref = reference.flat(t, orders)
        if np.shape(z_ref) != self._state_shape:
            raise ValueError(
                f"reference z_ref must have shape {self._state_shape}, got {np.shape(z_ref)}"
            )
        return z, z_ref, v_ref

    def _compute_vector(
        self, t: float, z_hat: ArrayLike, reference: Reference
    ) -> tuple[float | FloatArray, Diagnostics]:
        """:meth:`compute` for ``m > 1`` inputs or ``p > 1`` outputs: the same steps on arrays."""
        z, z_ref, v_ref = self._states(t, z_hat, reference, self.clf.reference_orders)
        start = perf_counter()
        e = z - z_ref
        terms = self.clf.terms(e, v_ref) if np.isfinite(e).all() else None
        if terms is not None and np.isfinite(terms.v_nom).all() and math.isfinite(terms.h):
            decision = self.decide(z, terms)
        else:
            decision = Decision(math.nan, "nonfinite_state")
        u = np.asarray(decision.u, dtype=np.float64)
        status, fallback = decision.status, decision.fallback
        if u.shape != (self.num_inputs,) or not np.isfinite(u).all():
            u, status, fallback = self._held_input, f"{status}:hold", True
        u = np.minimum(np.maximum(u, self.u_min), self.u_max)
        elapsed = perf_counter() - start
        self._held_input = u
        self.fallback_count += fallback
        diagnostics: Diagnostics = {
            "solve_time_s": elapsed,
            "status": status,
            "slack": decision.slack,
            "fallback": fallback,
            "v_des": np.full(self.clf.p, math.nan) if terms is None else np.atleast_1d(terms.v_nom),
            "saturated": (u - self.u_min <= self._lower_reach)
            | (self.u_max - u <= self._upper_reach),
        }
        if decision.extras:
            diagnostics.update(decision.extras)
        return (float(u[0]) if self.num_inputs == 1 else u.copy()), diagnostics
