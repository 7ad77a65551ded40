r"""Fixed-step integration of a flat system's true dynamics: classical RK4 under a held input.

Used by the closed-loop simulator (:mod:`flatgp_torch.simulation`) between control instants.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flatgp_torch._array import SCALAR_MATH
from flatgp_torch.systems.base import FlatSystem

__all__ = ["integrate_hold", "rk4_step"]

FloatArray = NDArray[np.float64]


def rk4_step(
    vector_field: Callable[[list[Any], Any], list[Any]],
    x: list[Any],
    u: Any,
    dt: float,
) -> list[Any]:
    r"""One classical Runge-Kutta step of :math:`\dot x = f(x, u)` with ``u`` held constant.

    .. math::

        x^+ = x + \tfrac{\Delta t}{6}(k_1 + 2 k_2 + 2 k_3 + k_4), \quad
        k_1 = f(x), \ k_2 = f(x + \tfrac{\Delta t}{2} k_1), \
        k_3 = f(x + \tfrac{\Delta t}{2} k_2), \ k_4 = f(x + \Delta t\, k_3).

    The state is a list of components, each a Python float (one rollout: no numpy call
    overhead) or an array over a batch of rollouts; both run the same operations in the same
    order, so a rollout's result does not depend on whether it is integrated in a batch.
    """
    half, sixth = 0.5 * dt, dt / 6.0
    k1 = vector_field(x, u)
    k2 = vector_field([xi + half * ki for xi, ki in zip(x, k1, strict=True)], u)
    k3 = vector_field([xi + half * ki for xi, ki in zip(x, k2, strict=True)], u)
    k4 = vector_field([xi + dt * ki for xi, ki in zip(x, k3, strict=True)], u)
    return [
        xi + sixth * (a + 2.0 * b + 2.0 * c + d)
        for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True)
    ]


def integrate_hold(
    plant: FlatSystem, x: FloatArray, u: FloatArray, sim_dt: float, substeps: int
) -> FloatArray:
    """``substeps`` RK4 steps of every row of ``x`` (``(B, state_dim)``) under held ``u`` (``(B,)``).

    One rollout is integrated on Python floats, a batch on its component arrays ``x[:, i]``.
    """
    if x.shape[0] == 1:
        state, held, xp = x[0].tolist(), float(u[0]), SCALAR_MATH
    else:
        state, held, xp = list(x.T), u, np
    vector_field = partial(plant.vector_field, xp)
    for _ in range(substeps):
        state = rk4_step(vector_field, state, held, sim_dt)
    return np.array([state]) if x.shape[0] == 1 else np.stack(state, axis=-1)
