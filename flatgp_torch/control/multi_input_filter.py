r"""The multi-input stability filter (DESIGN §5) with optional flat-state chance constraints.

For ``p`` flat outputs (one GP each: :math:`\mu_i(u) = c_i \cdot [1, u]`,
:math:`\sigma_i^2(u) = [1, u]^\top \Sigma_i [1, u]`) and ``m`` inputs,

.. math::

    \min_{u, d, s}\; \sum_i (\mu_i(u) - v_{des,i})^2 + \sum_i \sigma_i^2(u) + \rho d^2
    + \textstyle\sum_j \rho_j s_j^2

    \text{s.t.}\quad 2 w \cdot (\mu(u) - v_{nom}) + 2 \beta^{1/2}
    \sqrt{\textstyle\sum_i w_i^2 \sigma_i^2(u)} \le h + d, \qquad u_{min} \le u \le u_{max},

    \qquad a_j^\top (A_d z + B_d \mu(u)) + \Phi^{-1}(1 - \epsilon_j)
    \sqrt{\textstyle\sum_i (B_d^\top a_j)_i^2 \sigma_i^2(u)} \le b_j + s_j,

with :math:`w = B^\top P e`, :math:`h = e^\top (S - c_3 P) e` (independent GPs:
:math:`\mathrm{Var}[w \cdot v] = \sum_i w_i^2 \sigma_i^2`) and the chance constraints of
:mod:`~flatgp_torch.control.chance_constraints`. For ``p = m = 1`` without chance constraints
this is the scalar filter of :mod:`~flatgp_torch.control.socp`.

A control loop builds one :class:`MultiInputFilter` and calls :meth:`MultiInputFilter.solve_form`
with the posterior's ``affine_form`` per step (no shape checks, no projection, one reused data
reduction); :meth:`MultiInputFilter.solve` validates and projects first. Two paths return the
same :class:`MultiInputSolution`:

* ``method="clarabel"``: the reference, a DPP cvxpy problem built once per structure and
  solved by Clarabel (:mod:`~flatgp_torch.control.multi_input_cvxpy`);
* ``method="direct"``: Clarabel's own API on a persistent solver with data updates
  (:mod:`~flatgp_torch.control.multi_input_direct`), preceded by an exact shortcut: when the
  unconstrained minimiser of the tracking objective lies inside the bounds and meets every cone
  without slack, it is the optimum (all KKT conditions hold with zero multipliers).

Statuses as in :mod:`~flatgp_torch.control.socp`: ``optimal``, ``optimal_inaccurate``, the
``_retried`` variants (after a failure the solve repeated with ``equilibrate_enable=False``, and
on the direct path, if that fails too, by the cvxpy reference: on 41 of 12,800 steps of the
planar quadrotor's run Clarabel's own API stopped with ``InsufficientProgress``, twice, where
the reference solved the same data; a chance row 1e-5 dependent on :math:`u` was far inactive) and
``fallback:<reason>`` (``nonfinite_input``: NaN or infinity in the data, the input is then 0
clipped to the bounds and every slack NaN; ``no_input_effect`` when :math:`u` changes no
prediction, i.e. :math:`\operatorname{tr} Q` below
:data:`~flatgp_torch.control.filter_coefficients.INPUT_EFFECT_MIN`, ``solver_error``,
``nonfinite_solution`` or the solver's own status). Without finite bounds a flat objective
returns the clipped 0 when it is optimal to rounding (as the scalar filter,
:func:`~flatgp_torch.control.filter_coefficients.flat_choice`). The fallback
input is the unconstrained minimiser clipped to the bounds
(:func:`~flatgp_torch.control.multi_input_problem.fallback_input`); a fallback never raises, only
malformed arguments raise ``ValueError``. The slacks reported are always those the returned input
needs, :math:`\max(e_r(u), 0)`.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dposv

from flatgp_torch._psd import project_psd
from flatgp_torch.control.chance_constraints import FlatStateChanceConstraints
from flatgp_torch.control.filter_base import (
    FALLBACK_NO_INPUT_EFFECT,
    FALLBACK_NONFINITE_INPUT,
    RETRIED_SUFFIX,
    STATUS_OPTIMAL,
    FilterSolution,
)
from flatgp_torch.control.filter_coefficients import FLAT_TOLERANCE, INPUT_EFFECT_MIN
from flatgp_torch.control.multi_input_cvxpy import CvxpyFilterProblem
from flatgp_torch.control.multi_input_direct import DirectFilterProblem
from flatgp_torch.control.multi_input_problem import (
    FilterData,
    FilterReduction,
    FilterStructure,
    fallback_input,
)
from flatgp_torch.control.settings import FilterSettings

__all__ = [
    "MULTI_INPUT_METHODS",
    "MultiInputFilter",
    "MultiInputSolution",
    "solve_multi_input_filter",
]

FloatArray = NDArray[np.float64]
MultiInputMethod = Literal["direct", "clarabel"]
MULTI_INPUT_METHODS: tuple[MultiInputMethod, ...] = ("direct", "clarabel")
_PROBLEMS = {"direct": DirectFilterProblem, "clarabel": CvxpyFilterProblem}


@dataclass(frozen=True)
class MultiInputSolution(FilterSolution):
    r"""A :class:`~flatgp_torch.control.socp.FilterSolution` with ``u`` of shape ``(m,)``.

    Attributes:
        chance_slacks: ``(J,)`` the slacks :math:`s_j` of the chance constraints (empty without).
    """

    chance_slacks: FloatArray = field(default_factory=lambda: np.zeros(0))


def _bounds(value: ArrayLike | None, m: int, infinity: float, name: str) -> FloatArray:
    if value is None:
        return np.full(m, infinity)
    try:
        bound = np.broadcast_to(np.asarray(value, dtype=np.float64), (m,)).copy()
    except ValueError as error:
        raise ValueError(
            f"{name} must be a number or have m = {m} entries, got {value!r}"
        ) from error
    if np.isnan(bound).any() or (bound == -infinity).any():
        raise ValueError(f"{name} must be numbers below {infinity} (or None), got {value!r}")
    return bound


@functools.lru_cache(maxsize=64)
def _shared_problem(method: MultiInputMethod, structure: FilterStructure) -> Any:
    return _PROBLEMS[method](structure)


class MultiInputFilter:
    r"""The filter for fixed dimensions, bounds, weights and chance constraints; :meth:`solve` per step.

    Args:
        num_outputs: ``p``; num_inputs: ``m``.
        u_min, u_max: ``(m,)`` bounds (or scalars broadcast to ``(m,)``); ``None`` or
            :math:`\mp\infty` entries leave that side unbounded.
        beta_half, rho: as :class:`~flatgp_torch.control.settings.FilterSettings` (validated there).
        chance: flat-state chance constraints (their ``B_d`` must have ``p`` columns), or ``None``.
        method: ``"direct"`` (default) or ``"clarabel"`` (:data:`MULTI_INPUT_METHODS`).
        **solver_settings: Clarabel settings (``max_iter``, ``tol_gap_abs``, ...). Without them the
            solver of a structure is shared by every filter of that structure (not thread-safe).
    """

    def __init__(
        self,
        num_outputs: int,
        num_inputs: int,
        *,
        u_min: ArrayLike | None = None,
        u_max: ArrayLike | None = None,
        beta_half: float = FilterSettings.beta_half,
        rho: float = FilterSettings.rho,
        chance: FlatStateChanceConstraints | None = None,
        method: MultiInputMethod = "direct",
        **solver_settings: Any,
    ) -> None:
        settings = FilterSettings(beta_half=beta_half, rho=rho)
        for name, value in (("num_outputs", num_outputs), ("num_inputs", num_inputs)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if method not in MULTI_INPUT_METHODS:
            raise ValueError(f"method must be one of {MULTI_INPUT_METHODS}, got {method!r}")
        if chance is not None and chance.num_outputs != num_outputs:
            raise ValueError(
                f"the chance constraints' B_d has {chance.num_outputs} columns, expected p = {num_outputs}"
            )
        self.p, self.m = int(num_outputs), int(num_inputs)
        self.u_min = _bounds(u_min, self.m, -math.inf, "u_min")
        self.u_max = _bounds(u_max, self.m, math.inf, "u_max")
        if not (self.u_min <= self.u_max).all():
            raise ValueError(f"u_min must be <= u_max, got {self.u_min} and {self.u_max}")
        self.beta_half, self.rho = settings.beta_half, settings.rho
        self.chance = chance if chance is not None and len(chance) else None
        self.method = method
        self._zero = np.minimum(np.maximum(0.0, self.u_min), self.u_max)
        self._zero_x = np.concatenate(([1.0], self._zero))
        self._boxed = bool(np.isfinite(self.u_min).all() and np.isfinite(self.u_max).all())
        self._reduction = FilterReduction(
            self.p, self.m, beta_half=self.beta_half, rho=self.rho, chance=self.chance
        )
        rows = self._reduction.rows
        structure: FilterStructure = (
            self.p, self.m, rows,
            tuple(np.isfinite(self.u_min).tolist()), tuple(np.isfinite(self.u_max).tolist()),
        )  # fmt: skip
        self._structure, self._shared = structure, not solver_settings
        self._problem = self._problem_of(method)
        attempts = [solver_settings]
        if solver_settings.get("equilibrate_enable", True):
            attempts.append({**solver_settings, "equilibrate_enable": False})
        self._attempts = [tuple(sorted(settings.items())) for settings in attempts]
        self._reference: Any = None  # the direct path's last attempt, built at its first need
        self._bounds = list(zip(self.u_min.tolist(), self.u_max.tolist(), strict=True))

    def _problem_of(self, method: MultiInputMethod) -> Any:
        """This filter's problem of ``method`` (shared by the filters of its structure, unless
        it has its own solver settings)."""
        if self._shared:
            return _shared_problem(method, self._structure)
        return _PROBLEMS[method](self._structure)

    def _arrays(
        self, c: ArrayLike, sigma: ArrayLike, vectors: Iterable[ArrayLike], z: ArrayLike | None
    ) -> tuple[FloatArray, ...]:
        p, width = self.p, self.m + 1
        c = np.asarray(c, dtype=np.float64)
        sigma = np.asarray(sigma, dtype=np.float64)
        single = (width,), (width, width)  # p = 1 may drop the output axis, as the scalar filter
        shapes = (c.shape, sigma.shape)
        if shapes != ((p, width), (p, width, width)) and not (p == 1 and shapes == single):
            raise ValueError(
                f"expected c {(p, width)} and Sigma {(p, width, width)}, got {c.shape} and {sigma.shape}"
            )
        arrays = [c.reshape(p, width), sigma.reshape(p, width, width)]
        for name, value in zip(("v_des", "v_nom", "w"), vectors, strict=True):
            vector = np.asarray(value, dtype=np.float64)
            if vector.size != p:
                raise ValueError(f"{name} must have p = {p} entries, got shape {vector.shape}")
            arrays.append(vector.reshape(p))
        if self.chance is not None:
            size = self.chance.A_d.shape[0]
            state = None if z is None else np.asarray(z, dtype=np.float64)
            if state is None or state.shape != (size,):
                raise ValueError(f"z must be the stacked flat state of shape ({size},), got {z!r}")
            arrays.append(state)
        return tuple(arrays)

    def solve(
        self,
        c: ArrayLike,
        Sigma: ArrayLike,
        *,
        v_des: ArrayLike,
        v_nom: ArrayLike,
        w: ArrayLike,
        h: float,
        z: ArrayLike | None = None,
    ) -> MultiInputSolution:
        """Solve one step: ``c`` (p, m+1), ``Sigma`` (p, m+1, m+1), ``v_des``/``v_nom``/``w`` (p,),
        ``h``, ``z`` the stacked flat state (required with chance constraints). Never raises on data.

        The shapes are checked and ``Sigma`` is symmetrised and projected onto the PSD cone
        (:func:`~flatgp_torch._psd.project_psd`), then the step is :meth:`solve_form`'s."""
        start = time.perf_counter()
        c, sigma, v_des, v_nom, w, *state = self._arrays(c, Sigma, (v_des, v_nom, w), z)
        h = float(h)
        if not (
            math.isfinite(h)
            and all(np.isfinite(x).all() for x in (c, sigma, v_des, v_nom, w, *state))
        ):
            return self._nonfinite(start)
        sigma = project_psd(0.5 * (sigma + np.swapaxes(sigma, -1, -2)))
        return self._decide(start, c, sigma, v_des, v_nom, w, h, state[0] if state else None)

    def solve_form(
        self,
        c: FloatArray,
        Sigma: FloatArray,
        *,
        v_des: FloatArray,
        v_nom: FloatArray,
        w: FloatArray,
        h: float,
        z: FloatArray | None = None,
    ) -> MultiInputSolution:
        r""":meth:`solve` for trusted per-step values: no shape checks, no projection.

        ``c`` ``(p, m+1)`` and ``Sigma`` ``(p, m+1, m+1)`` float64 arrays, ``Sigma`` symmetric PSD
        (what :meth:`~flatgp_torch.gp.multi_output_posterior.MultiOutputPosterior.affine_form`
        returns); ``v_des``, ``v_nom``, ``w`` float64 arrays of shape ``(p,)``; ``h`` a float;
        ``z`` ``(n_z,)`` with chance constraints. Non-finite data still fall back
        (``fallback:nonfinite_input``, detected on the reduced data); never raises on data.
        """
        return self._decide(time.perf_counter(), c, Sigma, v_des, v_nom, w, h, z)

    def _decide(
        self,
        start: float,
        c: FloatArray,
        sigma: FloatArray,
        v_des: FloatArray,
        v_nom: FloatArray,
        w: FloatArray,
        h: float,
        z: FloatArray | None,
    ) -> MultiInputSolution:
        """The one implementation behind :meth:`solve` and :meth:`solve_form`."""
        data = self._reduction.reduce(c, sigma, v_des, v_nom, w, h, z)
        if not data.is_finite():
            return self._nonfinite(start)
        if not data.hessian.trace() >= INPUT_EFFECT_MIN:
            return self._result(data, self._zero.copy(), FALLBACK_NO_INPUT_EFFECT, start)
        if self.method == "direct":
            free = _free_minimiser(data, self._bounds)
            if free is not None:
                u, excess = free
                slacks = np.maximum(excess, 0.0, out=excess)
                return self._solution(data, u, slacks, STATUS_OPTIMAL, start, optimal=True)
        failure = ""
        for attempt, (problem, settings) in enumerate(self._solves()):
            u, label = problem.run(data, self.u_min, self.u_max, settings)
            if u is None:
                failure = label if problem is self._problem else failure  # the method's own
                continue
            status = label + (RETRIED_SUFFIX if attempt else "")
            return self._result(data, u, status, start, optimal=True)
        return self._fallback(data, failure, start)

    def _solves(self) -> Iterator[tuple[Any, tuple[tuple[str, Any], ...]]]:
        """The attempts in order: ``(problem, settings)`` (module docstring, statuses)."""
        for settings in self._attempts:
            yield self._problem, settings
        if self.method == "direct":
            if self._reference is None:
                self._reference = self._problem_of("clarabel")
            yield self._reference, self._attempts[0]

    def _nonfinite(self, start: float) -> MultiInputSolution:
        """Non-finite data: the input 0 clipped to the bounds, every slack NaN."""
        u = self._zero.copy()
        chance_slacks = np.full(self._reduction.rows - 1, math.nan)
        elapsed = time.perf_counter() - start
        return MultiInputSolution(
            u, math.nan, FALLBACK_NONFINITE_INPUT, elapsed, chance_slacks=chance_slacks
        )

    def _fallback(self, data: FilterData, status: str, start: float) -> MultiInputSolution:
        return self._result(data, fallback_input(data, self.u_min, self.u_max), status, start)

    def _result(
        self, data: FilterData, u: FloatArray, status: str, start: float, optimal: bool = False
    ) -> MultiInputSolution:
        r"""Clip ``u`` to the bounds (solvers meet them to tolerance) and attach the slacks it needs.

        ``u`` is replaced by the clipped 0 when that is as good to rounding (a flat objective, as
        :func:`~flatgp_torch.control.filter_coefficients.flat_choice`): for an ``optimal`` ``u``
        on the filter objective :math:`J` (first the cheap lower bound :math:`x_0^\top G x_0` of
        :math:`J(0)`), for a fallback on the tracking objective :math:`x^\top G x`; only with an
        infinite bound, as there.
        """
        u = np.minimum(np.maximum(u, self.u_min), self.u_max)
        return self._solution(data, u, np.maximum(data.excess(u), 0.0), status, start, optimal)

    def _solution(
        self,
        data: FilterData,
        u: FloatArray,
        slacks: FloatArray,
        status: str,
        start: float,
        optimal: bool,
    ) -> MultiInputSolution:
        """The solution of an input ``u`` within the bounds and its ``slacks`` (:meth:`_result`)."""
        if not self._boxed:
            u, slacks = self._flat_choice(data, u, slacks, optimal)
        return MultiInputSolution(
            u, float(slacks[0]), status, time.perf_counter() - start, chance_slacks=slacks[1:]
        )

    def _flat_choice(
        self, data: FilterData, u: FloatArray, slacks: FloatArray, optimal: bool
    ) -> tuple[FloatArray, FloatArray]:
        """``(u, slacks)`` or, if it is as good to rounding, the clipped 0 and its slacks."""
        x = np.concatenate(([1.0], u))
        value = float(x @ data.gram @ x)
        if optimal:
            value += float(data.weights @ (slacks * slacks))
        limit = value + FLAT_TOLERANCE * abs(value)
        far = float(np.abs(u - self._zero).max()) >= 1.0  # a flat valley, as flat_choice
        if (
            far
            and self._zero_x @ data.gram @ self._zero_x <= limit
            and (not optimal or data.objective(self._zero) <= limit)
        ):
            return self._zero.copy(), np.maximum(data.excess(self._zero), 0.0)
        return u, slacks


def _free_minimiser(
    data: FilterData, bounds: list[tuple[float, float]]
) -> tuple[FloatArray, FloatArray] | None:
    r"""The unconstrained minimiser and its :math:`e_r` if it is the optimum (finite, inside the
    ``(u_min_k, u_max_k)`` ``bounds``, every :math:`e_r \le 0`).

    :math:`Q u = -G_{u0}` by Cholesky (LAPACK ``dposv``); ``None`` if :math:`Q` is not positive
    definite (a singular :math:`Q`: the minimiser is not unique, the solver picks one). The
    checks compare Python floats (exact, and cheaper than numpy calls on ``m`` numbers).
    """
    _, u, info = dposv(data.hessian, -data.gram[1:, 0])
    if info != 0:
        return None
    values = u.tolist()
    if not all(
        lo <= x <= hi and math.isfinite(x) for x, (lo, hi) in zip(values, bounds, strict=True)
    ):
        return None
    excess = data.excess(u)
    return (u, excess) if all(e <= 0.0 for e in excess.tolist()) else None


def solve_multi_input_filter(
    c: ArrayLike,
    Sigma: ArrayLike,
    *,
    v_des: ArrayLike,
    v_nom: ArrayLike,
    w: ArrayLike,
    h: float,
    u_min: ArrayLike | None = None,
    u_max: ArrayLike | None = None,
    beta_half: float = FilterSettings.beta_half,
    rho: float = FilterSettings.rho,
    method: MultiInputMethod = "direct",
    chance: FlatStateChanceConstraints | None = None,
    z: ArrayLike | None = None,
) -> MultiInputSolution:
    r"""Solve the filter once; ``p`` and ``m`` are read from ``c`` (shape ``(p, m+1)``; ``(m+1,)`` is p = 1).

    Arguments as :meth:`MultiInputFilter.solve` and :class:`MultiInputFilter`. The solver of each
    structure is built once and reused; a control loop builds a :class:`MultiInputFilter` once.
    """
    shape = np.shape(c)
    if len(shape) not in (1, 2) or shape[-1] < 2:
        raise ValueError(f"c must have shape (p, m + 1) or (m + 1,) with m >= 1, got {shape}")
    p, width = (1, shape[0]) if len(shape) == 1 else shape
    solver = MultiInputFilter(
        p, width - 1, u_min=u_min, u_max=u_max, beta_half=beta_half, rho=rho, chance=chance,
        method=method,
    )  # fmt: skip
    return solver.solve(c, Sigma, v_des=v_des, v_nom=v_nom, w=w, h=h, z=z)
