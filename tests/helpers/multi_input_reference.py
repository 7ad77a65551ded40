"""Independent truth for the multi-input filter: random instances, the objective, scipy's minimiser.

Written from DESIGN §5 and the chance-constraint formula of issue 12 directly, not from the
package: J(u) = sum_i (c_i . x - v_des_i)^2 + sum_i x^T S_i x + rho max(g_0, 0)^2
+ sum_j rho_j max(g_j, 0)^2 with x = [1, u],
g_0 = 2 w . (C x - v_nom) + 2 b sqrt(sum_i w_i^2 x^T S_i x) - h and
g_j = a_j . (A_d z + B_d C x) + Phi^-1(1 - eps_j) sqrt(sum_i (B_d^T a_j)_i^2 x^T S_i x) - b_j,
the SOCP objective at its optimal slacks, minimised by scipy's L-BFGS-B from many starts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize
from scipy.stats import norm

from flatgp_torch.control.chance_constraints import ChanceConstraint, FlatStateChanceConstraints

FAMILIES = (
    "generic",
    "active",
    "infeasible",
    "w_zero",
    "singular",
    "zero_width",
    "one_sided",
    "unbounded",
    "chance",
)


@dataclass
class Instance:
    c: np.ndarray  # (p, m + 1)
    sigma: np.ndarray  # (p, m + 1, m + 1), PSD by construction
    v_des: np.ndarray
    v_nom: np.ndarray
    w: np.ndarray
    h: float
    u_min: np.ndarray
    u_max: np.ndarray
    beta_half: float = 2.0
    rho: float = 625.0
    chance: list[tuple[np.ndarray, float, float, float]] = field(default_factory=list)
    a_d: np.ndarray | None = None
    b_d: np.ndarray | None = None
    z: np.ndarray | None = None

    @property
    def m(self) -> int:
        return self.c.shape[1] - 1

    def kwargs(self) -> dict:
        return {"v_des": self.v_des, "v_nom": self.v_nom, "w": self.w, "h": self.h}


def random_instance(rng: np.random.Generator, family: str, p: int = 2, m: int = 2) -> Instance:
    """One instance of ``family`` (see FAMILIES); PSD Sigma built as A A^T, exactly singular if asked."""
    width = m + 1
    c = rng.normal(size=(p, width)) * rng.uniform(0.2, 3.0)
    rank = 1 if family == "singular" else width
    factor = rng.normal(size=(p, width, rank)) * 10.0 ** rng.uniform(-3, 0)
    sigma = factor @ np.swapaxes(factor, 1, 2)
    v_nom = rng.normal(size=p)
    v_des = v_nom + rng.normal(size=p) * (20.0 if family in ("active", "infeasible") else 2.0)
    w = np.zeros(p) if family == "w_zero" else rng.normal(size=p) * 10.0 ** rng.uniform(-2, 1)
    h = float(rng.normal() * (-50.0 if family == "infeasible" else 1.0))
    if family == "infeasible":
        h = -abs(h)
    half = rng.uniform(0.1, 5.0, size=m)
    centre = rng.normal(size=m)
    u_min, u_max = centre - half, centre + half
    if family == "zero_width":
        u_max[0] = u_min[0]
    if family == "one_sided":
        u_min[0] = -math.inf
        u_max[-1] = math.inf
    if family == "unbounded":
        u_min[:], u_max[:] = -math.inf, math.inf
    instance = Instance(c, sigma, v_des, v_nom, w, h, u_min, u_max)
    if family == "chance":
        order = 3
        dt = 0.05
        block = np.array([[1, dt, dt**2 / 2], [0, 1, dt], [0, 0, 1]])
        instance.a_d = np.kron(np.eye(p), block)
        instance.b_d = np.kron(np.eye(p), np.array([[dt**3 / 6], [dt**2 / 2], [dt]]))
        instance.z = rng.normal(size=p * order)
        for _ in range(2):
            a = rng.normal(size=p * order)
            b = float(a @ instance.a_d @ instance.z + rng.normal() * 0.01)
            instance.chance.append(
                (a, b, float(rng.uniform(0.01, 0.5)), float(rng.uniform(1, 1e4)))
            )
    return instance


def objective(instance: Instance, u: np.ndarray) -> float:
    """J(u), written from the problem statement (see the module docstring)."""
    x = np.concatenate([[1.0], u])
    mean = instance.c @ x
    var = np.maximum(np.einsum("i,pij,j->p", x, instance.sigma, x), 0.0)
    value = float(np.sum((mean - instance.v_des) ** 2) + np.sum(var))
    clf = (
        2 * instance.w @ (mean - instance.v_nom)
        + 2 * instance.beta_half * math.sqrt(float(instance.w**2 @ var))
        - instance.h
    )
    value += instance.rho * max(clf, 0.0) ** 2
    for a, b, epsilon, weight in instance.chance:
        g = instance.b_d.T @ a
        excess = (
            a @ (instance.a_d @ instance.z + instance.b_d @ mean)
            + norm.ppf(1 - epsilon) * math.sqrt(float(g**2 @ var))
            - b
        )
        value += weight * max(excess, 0.0) ** 2
    return value


def reference_minimum(
    instance: Instance, rng: np.random.Generator, starts: int = 8
) -> tuple[float, np.ndarray]:
    """The best of L-BFGS-B runs from ``starts`` random points (and the box centre) on J."""
    bounds = [
        (None if math.isinf(lo) else lo, None if math.isinf(hi) else hi)
        for lo, hi in zip(instance.u_min, instance.u_max, strict=True)
    ]
    lo = np.where(np.isfinite(instance.u_min), instance.u_min, -10.0)
    hi = np.where(np.isfinite(instance.u_max), instance.u_max, 10.0)
    lo, hi = np.minimum(lo, hi), np.maximum(hi, lo)
    best_value, best_u = math.inf, (lo + hi) / 2
    points = [(lo + hi) / 2] + [rng.uniform(lo, hi) for _ in range(starts)]
    for start in points:
        result = minimize(
            lambda u: objective(instance, u), start, method="L-BFGS-B", bounds=bounds,
            options={"ftol": 1e-15, "gtol": 1e-12, "maxiter": 2000},
        )  # fmt: skip
        value = objective(instance, result.x)
        if value < best_value:
            best_value, best_u = value, np.clip(result.x, instance.u_min, instance.u_max)
    return best_value, best_u


def kkt_residual(
    instance: Instance, u: np.ndarray, step: float = 1e-6, at_bound: float = 1e-7
) -> float:
    """Projected-gradient norm of J at ``u`` (central differences; bound-blocked components dropped).

    A component within ``at_bound * (1 + |bound|)`` of a bound counts as on it (solvers meet bounds
    to a tolerance). Not meaningful at a kink of sqrt(var) (singular Sigma).
    """
    gradient = np.zeros_like(u)
    for k in range(len(u)):
        delta = np.zeros_like(u)
        delta[k] = step * max(1.0, abs(u[k]))
        gradient[k] = (objective(instance, u + delta) - objective(instance, u - delta)) / (
            2 * delta[k]
        )
    lower, upper = (np.where(np.isfinite(b), b, 0.0) for b in (instance.u_min, instance.u_max))
    at_low = np.isfinite(instance.u_min) & (u <= lower + at_bound * (1 + np.abs(lower)))
    at_high = np.isfinite(instance.u_max) & (u >= upper - at_bound * (1 + np.abs(upper)))
    projected = np.where(at_low, np.minimum(gradient, 0.0), gradient)
    projected = np.where(at_high, np.maximum(projected, 0.0), projected)
    projected = np.where(at_low & at_high, 0.0, projected)
    return float(np.linalg.norm(projected))


RELATIVE_GAP = 1e-5
"""Objective gap allowed to the scipy reference: Clarabel's default tolerances (DESIGN §3)."""


def chance_of(instance: Instance) -> FlatStateChanceConstraints | None:
    """The instance's chance constraints as the library's object (``None`` without any)."""
    if not instance.chance:
        return None
    constraints = tuple(
        ChanceConstraint(a=tuple(a), b=b, epsilon=eps, slack_weight=weight)
        for a, b, eps, weight in instance.chance
    )
    return FlatStateChanceConstraints(instance.a_d, instance.b_d, constraints)
