r"""The checks of an exported posterior against the plant's true flat input.

:class:`PosteriorCheck` compares the numpy posterior with :math:`v = \psi(z, u)` on samples
:math:`(z_i, u_i, v_i)`; the training pipeline runs it on the held-out block and on
:func:`evaluation_reference_rollout` (the nominal LQR on the first evaluation reference),
with the :math:`\beta^{1/2}` of :func:`checked_beta_half`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from flatgp_torch.config import ExperimentConfig
from flatgp_torch.control.controllers import make_controller
from flatgp_torch.control.settings import FilterSettings
from flatgp_torch.data import TrainingData
from flatgp_torch.pipelines.components import Components, reference_from_config
from flatgp_torch.report.calibration import calibration, conformal_beta_half
from flatgp_torch.schema import to_data
from flatgp_torch.simulation import Rollout, simulate

__all__ = [
    "PosteriorCheck",
    "checked_beta_half",
    "evaluation_reference_rollout",
    "evaluation_reference_spec",
]


@dataclass(frozen=True)
class PosteriorCheck:
    r"""The posterior against the true flat input :math:`v_i = \psi(z_i, u_i)` of the plant.

    ``mean`` and ``sigma`` are the posterior's :math:`\mu(z_i, u_i)` and
    :math:`\sigma(z_i, u_i)`, ``nominal`` the nominal model's :math:`\hat\psi(z_i, u_i)`.
    ``gain_agreement`` (one input and one output) is the share of samples at which the
    posterior's input gain :math:`\partial\mu / \partial u = c_1(z_i)` has the sign of the
    nominal model's :math:`\hat\beta(z_i)`: a controller that inverts a gain of the wrong sign
    pushes the wrong way, however small the RMSE of :math:`\mu` along the samples (the input
    and the state are correlated along one trajectory, so :math:`\alpha` and :math:`\beta` can
    trade off there).
    """

    t: np.ndarray
    v_true: np.ndarray
    mean: np.ndarray
    sigma: np.ndarray
    nominal: np.ndarray
    beta_half: float
    gain_agreement: float | None = None

    @classmethod
    def of(
        cls,
        posterior: Any,
        nominal: Any,
        t: np.ndarray,
        z: np.ndarray,
        u: np.ndarray,
        v_true: np.ndarray,
        beta_half: float,
    ) -> PosteriorCheck:
        """Predict at the true flat states ``z`` (T, n) under the applied inputs ``u`` (T,)."""
        mean, var = posterior.predict(z, u)
        gain_agreement = None
        if np.ndim(u) == 1 and np.ndim(v_true) == 1:
            gain = posterior.affine_form(z).c[:, 1]
            nominal_gain = np.asarray(nominal.beta(z), dtype=np.float64).reshape(gain.shape)
            gain_agreement = float(np.mean(np.sign(gain) == np.sign(nominal_gain)))
        return cls(
            t=np.asarray(t, dtype=np.float64),
            v_true=np.asarray(v_true, dtype=np.float64),
            mean=mean,
            sigma=np.sqrt(np.maximum(var, 0.0)),
            nominal=np.asarray(nominal.flat_input(z, u), dtype=np.float64),
            beta_half=beta_half,
            gain_agreement=gain_agreement,
        )

    @classmethod
    def per_output(
        cls,
        posterior: Any,
        nominal: Any,
        t: np.ndarray,
        z: np.ndarray,
        u: np.ndarray,
        v_true: np.ndarray,
        beta_half: float,
    ) -> tuple[PosteriorCheck, ...]:
        """One check per flat output of a multi-output posterior: ``u`` (T, m), ``v_true`` (T, p)."""
        whole = cls.of(posterior, nominal, t, z, u, v_true, beta_half)
        return tuple(
            cls(
                t=whole.t,
                v_true=whole.v_true[:, i],
                mean=whole.mean[:, i],
                sigma=whole.sigma[:, i],
                nominal=whole.nominal[:, i],
                beta_half=beta_half,
            )
            for i in range(whole.v_true.shape[1])
        )

    def summary(self) -> dict[str, Any]:
        r"""Sample count and time span, RMSE of :math:`\mu` and of the nominal model, coverage."""
        error = self.mean - self.v_true
        return {
            "num_points": int(self.t.size),
            "t_start_s": float(self.t[0]),
            "t_end_s": float(self.t[-1]),
            "rmse": float(np.sqrt(np.mean(error**2))),
            "nominal_rmse": float(np.sqrt(np.mean((self.nominal - self.v_true) ** 2))),
            "coverage": float(np.mean(np.abs(error) <= self.beta_half * self.sigma)),
            "calibration": calibration(self.mean, self.sigma, self.v_true).to_data(),
            "input_gain_sign_agreement": self.gain_agreement,
        }


def evaluation_reference_spec(config: ExperimentConfig) -> dict[str, Any]:
    r"""The first evaluation reference: first scenario at its first :math:`\omega` (the
    plane-reference keys only when set)."""
    reference = to_data(config.evaluation.scenarios[0].references()[0])
    return {key: value for key, value in reference.items() if value is not None}


def evaluation_reference_rollout(components: Components) -> Rollout:
    """The nominal LQR (unconstrained, true-state feedback) on the first evaluation reference."""
    evaluation = components.config.evaluation
    key = "evaluation.scenarios.0"
    return simulate(
        components.plant,
        make_controller(
            "nominal_lqr", clf=components.clf, nominal=components.nominal, posterior=None
        ),
        reference_from_config(evaluation_reference_spec(components.config), key),
        duration=evaluation.duration,
        control_dt=evaluation.control_dt,
        sim_dt=evaluation.sim_dt,
    )


def _beta_half(config: ExperimentConfig) -> float:
    """The SOCP's beta^(1/2): the first ``socp`` entry's, else the filter default (the paper's)."""
    for entry in config.controllers:
        if entry.name == "socp" and "beta_half" in entry.params:
            return float(entry.params["beta_half"])
    return FilterSettings().beta_half


def checked_beta_half(config: ExperimentConfig, posterior: Any, held_out: TrainingData) -> float:
    r"""The :math:`\beta^{1/2}` a posterior is checked (and, if calibrated, evaluated) with:
    split-conformal on the held-out block of its own targets when ``gp.calibrate_beta``
    (:func:`~flatgp_torch.report.calibration.conformal_beta_half`), else :func:`_beta_half`."""
    if not config.gp.calibrate_beta:
        return _beta_half(config)
    mean, var = posterior.predict(held_out.z, held_out.u)
    return conformal_beta_half(mean, np.sqrt(var), held_out.v)
