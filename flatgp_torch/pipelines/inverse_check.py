r"""The inverse GP of [5] against the plant's true inverse correction, along sampled states.

For a control-affine plant :math:`\psi(z, u) = \alpha(z) + \beta(z) u` and nominal model
:math:`\hat\psi = \hat\alpha + \hat\beta u`, the correction the inverse GP learns is

.. math::

    g(z, v) = \hat\psi\big(z, \psi^{-1}(z, v)\big) - v, \qquad
    1 + \frac{\partial g}{\partial v} = \frac{\hat\beta(z)}{\beta(z)},

so the ratio's denominator of the robust LQR has a known true value. :func:`inverse_check`
reports, at true flat states :math:`z_i` and flat inputs :math:`v_i`: the RMSE of :math:`\mu`
against :math:`g`, the median of the learned :math:`1 + \partial\mu/\partial v` next to the true
:math:`\hat\beta/\beta`, the fraction of points where it is :math:`\le 0`, and the median bound
:math:`c` of the first ``robust_lqr`` entry's settings with the fraction of points where it is
at the cap :math:`c_0` (errors in variables: EKF targets pull :math:`\partial\mu/\partial v`
towards :math:`-1`, see ``docs/robust_lqr.md``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from flatgp_torch.config import ConfigError, ExperimentConfig
from flatgp_torch.control.robust_inverse import InverseModel, inverse_robust_step
from flatgp_torch.control.robust_settings import RobustSettings
from flatgp_torch.pipelines.components import Components

__all__ = ["inverse_check", "robust_settings"]


def robust_settings(config: ExperimentConfig) -> RobustSettings:
    """The settings of the first ``robust_lqr`` entry of ``config`` (the paper's if none).

    Raises:
        ConfigError: at ``controllers.<i>.params``, for an unknown or invalid parameter.
    """
    for index, entry in enumerate(config.controllers):
        if entry.name == "robust_lqr":
            try:
                return RobustSettings(**entry.params)
            except (TypeError, ValueError) as error:
                raise ConfigError(f"controllers.{index}.params", str(error)) from None
    return RobustSettings()


def inverse_check(
    inverse: InverseModel,
    components: Components,
    z: ArrayLike,
    v: ArrayLike,
    config: ExperimentConfig,
) -> dict[str, Any]:
    """The inverse GP at true states ``z`` (T, n) and flat inputs ``v`` (T,) (module docstring)."""
    z = np.asarray(z, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    plant, nominal = components.plant, components.nominal
    truth = np.asarray(nominal.flat_input(z, plant.inverse(z, v)), dtype=np.float64) - v
    slope_truth = np.asarray(nominal.beta(z) / plant.beta(z), dtype=np.float64)
    prediction = inverse.predict(z, v)
    slope = 1.0 + np.asarray(prediction.mean_derivative)
    settings = robust_settings(config)
    steps = [
        inverse_robust_step(inverse, zi, vi, 0.0, settings) for zi, vi in zip(z, v, strict=True)
    ]
    return {
        "num_points": int(v.size),
        "rmse": float(np.sqrt(np.mean((np.asarray(prediction.mean) - truth) ** 2))),
        "denominator_median": float(np.median(slope)),
        "denominator_true_median": float(np.median(slope_truth)),
        "denominator_nonpositive": float(np.mean(slope <= 0.0)),
        "bound_median": float(np.median([s.bound for s in steps])),
        "bound_at_cap": float(np.mean([not s.attained for s in steps])),
    }
