r"""The interface every tracking controller implements, and the per-step values it works with.

:class:`Controller` owns the outer loop, timing, saturation and loop safety described in
:mod:`flatgp_torch.control.controllers`, and :class:`Decision`, what a controller decided at one
step; the controllers read the posterior as a
:class:`~flatgp_torch.control.affine_form.SingleInputForm`.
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
from flatgp_torch.systems.base import FlatSystem, check_input_bounds

__all__ = [
    "Controller",
    "Decision",
    "Diagnostics",
    "Posterior",
    "Reference",
    "check_method",
    "check_nominal",
    "check_positive",
    "check_posterior",
    "query_affine_form",
    "theorem_1",
]

Diagnostics = dict[str, float | str | bool]

_SATURATION_RTOL = 1e-9


class Reference(Protocol):
    def flat(self, t: float, n: int) -> tuple[Any, Any]: ...


class Posterior(Protocol):
    def affine_form(self, z: Any) -> tuple[Any, Any]: ...


class Decision(NamedTuple):
    """What a controller decided at one step, before the loop-safety layer."""

    u: float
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
    def decide(self, z: np.ndarray, terms: ClfTerms) -> Decision:
        r"""The input for flat state ``z`` given the CLF's :class:`~flatgp_torch.control.clf.ClfTerms`.

        The desired flat input is ``terms.v_nom`` (:math:`v_{des} = v_{nom}`); all terms are finite.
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
