"""The inverse-GP check against the plant's true inverse correction, and its settings."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from flatgp_torch.config import ConfigError, load_config
from flatgp_torch.pipelines.components import build_components
from flatgp_torch.pipelines.inverse_check import inverse_check, robust_settings
from tests.helpers.cli_runs import QUICK


class TrueInverse:
    """The exact correction g(z, v) = psi_hat(z, psi^-1(z, v)) - v, its v-derivative by finite
    differences, zero variances: what a perfect inverse GP would predict."""

    noise_variance = 0.0

    def __init__(self, plant, nominal) -> None:
        self.plant, self.nominal = plant, nominal

    def g(self, z, v):
        return np.asarray(self.nominal.flat_input(z, self.plant.inverse(z, v))) - v

    def predict(self, z, v):
        step = 1e-5
        slope = (self.g(z, np.asarray(v) + step) - self.g(z, np.asarray(v) - step)) / (2 * step)
        zeros = np.zeros_like(np.asarray(v, dtype=float))
        return SimpleNamespace(
            mean=self.g(z, v), variance=zeros, mean_derivative=slope, derivative_variance=zeros
        )


def test_a_perfect_inverse_has_zero_error_the_true_denominator_and_no_capped_bound() -> None:
    config = load_config(QUICK)
    components = build_components(config)
    rng = np.random.default_rng(0)
    z = rng.normal(0.0, [0.2, 0.3, 0.5], size=(50, 3))
    v = rng.normal(0.0, 2.0, size=50)
    check = inverse_check(
        TrueInverse(components.plant, components.nominal), components, z, v, config
    )
    assert check["rmse"] == pytest.approx(0.0, abs=1e-12)
    assert check["denominator_median"] == pytest.approx(check["denominator_true_median"], rel=1e-6)
    assert check["bound_at_cap"] == 0.0 and check["bound_median"] == 0.0  # no uncertainty
    assert check["denominator_nonpositive"] == 0.0


def test_robust_settings_name_the_config_key() -> None:
    config = load_config(QUICK, ["controllers.2.params={delta: 0.1, boundary_layer: 0.5}"])
    assert robust_settings(config).delta == 0.1 and robust_settings(config).boundary_layer == 0.5
    with pytest.raises(ConfigError, match=r"controllers\.2\.params: delta must lie"):
        robust_settings(load_config(QUICK, ["controllers.2.params={delta: 1.5}"]))
