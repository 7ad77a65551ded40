r"""The robust LQR of [5] as its authors built it: an inverse GP and a ratio-of-Gaussians bound.

[5] is Greeff & Schoellig, "Exploiting Differential Flatness for Robust Learning-Based Tracking
Control Using Gaussian Processes", IEEE L-CSS 2021; the authors' controller is
``quad_1D/controllers.py``, class ``RobustLQR``, of utiasDSL/fmpc_socp (``docs/robust_lqr.md``
gives the line references). A GP of the inverse correction :math:`g(z, v)`
(:class:`~flatgp_torch.gp.inverse_posterior.InversePosterior`), trained on
:math:`\hat\psi(z_i, u_i) - v_i` at inputs :math:`(z_i, v_i)`, gives the commanded flat input
that realises a desired one, :math:`F(v) = v + g(z, v)`. At every step, with
:math:`v_{des} = v_{ref} - K e` and :math:`w = e^\top P B`:

.. math::

    \mu, \sigma^2, \mu'_v, \sigma'^2_v = \text{the GP at } (z, v_{des}):\
    E[g],\ \operatorname{Var}[g],\ E[\partial g / \partial v],\
    \operatorname{Var}[\partial g / \partial v].

**The bound.** The controller commands :math:`\hat F(v_c) = v_c + \mu` for
:math:`v_c = v_{des} + v_{rob}`; the plant realises the :math:`v` with
:math:`F(v) = \hat F(v_c)`, so :math:`F(v) - F(v_c) = \mu - g(v_c) =: X` and, by the mean value
theorem, :math:`v - v_c = X / (1 + \partial g / \partial v(\xi))`. With the GP,
:math:`X \sim \mathcal N(0, \sigma^2 + \sigma_n^2)` (the authors' GPy ``predict`` includes the
likelihood noise :math:`\sigma_n^2`) and the denominator is read as
:math:`Y \sim \mathcal N(1 + \mu'_v, \sigma'^2_v)`, uncorrelated with :math:`X`. The bound is
the smallest :math:`c \in [0, c_0]` with

.. math:: \Pr\{|X / Y| \le c\} = \sqrt{1 - \delta},

computed exactly from Hinkley's (1969) closed-form CDF of the ratio
(:func:`~flatgp_torch.control.ratio_bound.ratio_bound`); when even :math:`c_0` does not reach
the probability (a denominator whose mean is near 0: a heavy-tailed ratio), :math:`c = c_0`.

**The input.**

.. math::

    v_{rob} = -c\,\varsigma(w), \qquad u = \hat\psi^{-1}(z,\ v_{des} + \mu + v_{rob}),

:math:`\varsigma(w) = \mathrm{sign}(w)` as in the authors' code (their boundary layer is
commented out), or :math:`\mathrm{clip}(w / \varepsilon, -1, 1)` with ``boundary_layer``
:math:`\varepsilon > 0`; the input is saturated at the bounds. The paper's values are
:math:`\delta = 0.05`, :math:`c_0 = 100`.

The GP is a model of the *inverse* map, trained with :math:`v_i` both an input and part of the
target: with estimated :math:`\hat v_i` (EKF data) this is an errors-in-variables problem that
pulls :math:`\partial\mu/\partial v` towards :math:`-1` and the bound to its cap
(``docs/robust_lqr.md``); the train pipeline measures it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import numpy as np

from flatgp_torch.control.clf import ClfDesign, ClfTerms
from flatgp_torch.control.controller_base import Controller, Decision, check_nominal
from flatgp_torch.control.ratio_bound import DEFAULT_CAP, ratio_bound
from flatgp_torch.control.robust_settings import (
    DEFAULT_BOUNDARY_LAYER,
    DEFAULT_DELTA,
    RobustSettings,
)
from flatgp_torch.systems.base import FlatSystem

__all__ = [
    "InverseModel",
    "InverseRobustLQR",
    "InverseRobustStep",
    "inverse_robust_step",
]


class InverseModel(Protocol):
    """What the controller reads of the inverse GP (an ``InversePosterior``)."""

    @property
    def noise_variance(self) -> float: ...

    def predict(self, z: Any, v: Any) -> Any: ...


@dataclass(frozen=True)
class InverseRobustStep:
    r"""One step of the robust LQR of [5].

    Attributes:
        v_command: :math:`v_{des} + \mu + v_{rob}`, the flat input handed to the nominal inverse
            (NaN when the GP's output is not finite).
        mean: :math:`\mu`.
        denominator: :math:`1 + \partial\mu/\partial v`, the mean of the ratio's denominator.
        bound: :math:`c`.
        attained: ``False`` when :math:`c` is the cap without reaching the probability.
        v_rob: :math:`-c\,\varsigma(w)`.
    """

    v_command: float
    mean: float
    denominator: float
    bound: float
    attained: bool
    v_rob: float


def inverse_robust_step(
    inverse: InverseModel, z: Any, v_des: float, w: float, settings: RobustSettings
) -> InverseRobustStep:
    """The commanded flat input of [5] at flat state ``z`` (module docstring)."""
    p = inverse.predict(z, v_des)
    mean, variance = float(p.mean), float(p.variance) + inverse.noise_variance
    denominator, derivative_variance = 1.0 + float(p.mean_derivative), float(p.derivative_variance)
    if not all(map(math.isfinite, (mean, variance, denominator, derivative_variance))):
        return InverseRobustStep(math.nan, mean, denominator, math.nan, False, math.nan)
    bound = ratio_bound(
        settings.probability,
        0.0,
        denominator,
        math.sqrt(variance),
        math.sqrt(derivative_variance),
        cap=settings.max_bound,
    )
    v_rob = -bound.c * settings.direction(w)
    return InverseRobustStep(
        v_des + mean + v_rob, mean, denominator, bound.c, bound.attained, v_rob
    )


class InverseRobustLQR(Controller):
    r"""The robust LQR of [5] on an inverse GP (module docstring); registered as ``robust_lqr``.

    ``posterior`` is the inverse GP (an :class:`InverseModel`), ``nominal`` the model whose
    inverse turns the commanded flat input into :math:`u`. Diagnostics add ``bound`` (:math:`c`),
    ``denominator`` (:math:`1 + \partial\mu/\partial v`), ``mu``, ``v_rob`` and
    ``bound_attained``; a bound at the cap is used, not a fallback (as in the authors' code).
    """

    name: ClassVar[str] = "robust_lqr"

    def __init__(
        self,
        posterior: InverseModel,
        nominal: FlatSystem,
        clf: ClfDesign,
        input_bounds: tuple[float, float] | None = None,
        delta: float = DEFAULT_DELTA,
        max_bound: float = DEFAULT_CAP,
        boundary_layer: float = DEFAULT_BOUNDARY_LAYER,
    ) -> None:
        super().__init__(clf, input_bounds)
        if not callable(getattr(posterior, "predict", None)) or not hasattr(
            posterior, "noise_variance"
        ):
            raise TypeError(
                "robust_lqr needs the inverse GP (predict(z, v), noise_variance), got "
                f"{type(posterior).__name__}"
            )
        self.posterior, self.nominal = posterior, check_nominal(nominal)
        self.settings = RobustSettings(delta, max_bound, boundary_layer)

    def decide(self, z: np.ndarray, terms: ClfTerms) -> Decision:
        step = inverse_robust_step(self.posterior, z, terms.v_nom, terms.w, self.settings)
        if not math.isfinite(step.v_command):
            return Decision(math.nan, "nonfinite_posterior")
        extras = {
            "bound": step.bound,
            "denominator": step.denominator,
            "mu": step.mean,
            "v_rob": step.v_rob,
            "bound_attained": step.attained,
        }
        status = "ok" if step.attained else "bound_at_cap"
        return Decision(float(self.nominal.inverse(z, step.v_command)), status, extras=extras)
