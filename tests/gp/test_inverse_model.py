"""The inverse GP's training set (the authors' target), its fit with fit_gp, and its exported
arrays against gpytorch's eval-mode predictions of the fitted model."""

from __future__ import annotations

import gpytorch
import numpy as np
import pytest
import torch

from flatgp_torch.gp.fit import fit_gp
from flatgp_torch.gp.inverse_model import (
    InverseGP,
    inverse_posterior,
    inverse_posterior_arrays,
    inverse_training_set,
)
from flatgp_torch.systems import make_system
from tests.helpers.gp_models import BIG


def test_target_is_the_nominal_flat_input_of_u_minus_v() -> None:
    nominal = make_system("quadrotor_1d", variant="nominal")
    rng = np.random.default_rng(0)
    z, u, v = rng.normal(size=(20, 3)), rng.normal(size=20), rng.normal(size=20)
    inputs, targets = inverse_training_set(z, u, v, nominal)
    alpha, beta = zip(*(nominal.alpha_beta_of_floats(list(row)) for row in z), strict=True)
    np.testing.assert_allclose(targets, np.array(alpha) + np.array(beta) * u - v, atol=1e-12)
    np.testing.assert_array_equal(inputs, np.column_stack([z, v]))
    # the commanded input realises the measured v: u = nominal inverse of (v + g)
    np.testing.assert_allclose(nominal.inverse(z, v + targets), u, atol=1e-10)


def test_rejects_mismatched_arrays() -> None:
    nominal = make_system("quadrotor_1d", variant="nominal")
    with pytest.raises(ValueError, match="need z"):
        inverse_training_set(np.zeros((3, 3)), np.zeros(2), np.zeros(3), nominal)


@pytest.fixture(scope="module")
def fitted() -> InverseGP:
    rng = np.random.default_rng(1)
    x = rng.uniform(-1.0, 1.0, (60, 4))
    y = 0.3 * np.sin(2 * x[:, 3]) + 0.2 * x[:, 0] + 0.01 * rng.standard_normal(60)
    model = InverseGP(torch.from_numpy(x), torch.from_numpy(y), constant_mean=True).double()
    model, _ = fit_gp(model, iterations=60, lr=0.05, progress=False)
    return model


def test_exported_posterior_equals_gpytorch(fitted: InverseGP) -> None:
    queries = torch.from_numpy(np.random.default_rng(2).uniform(-1.0, 1.0, (6, 4)))
    with torch.no_grad(), gpytorch.settings.max_cholesky_size(BIG):
        reference = fitted(queries)
    runtime = inverse_posterior(fitted)
    prediction = runtime.predict(queries[:, :3].numpy(), queries[:, 3].numpy())
    np.testing.assert_allclose(prediction.mean, reference.mean.numpy(), atol=1e-9)
    np.testing.assert_allclose(prediction.variance, reference.variance.numpy(), atol=1e-9)
    for i, query in enumerate(queries):
        with gpytorch.settings.max_cholesky_size(BIG):
            gradient = torch.autograd.functional.jacobian(
                lambda q: fitted(q.unsqueeze(0)).mean[0], query
            )
        assert prediction.mean_derivative[i] == pytest.approx(float(gradient[-1]), abs=1e-8)


def test_arrays_are_float64_contiguous_and_consistent(fitted: InverseGP) -> None:
    arrays = inverse_posterior_arrays(fitted)
    assert all(a.dtype == np.float64 for a in arrays.values())
    assert arrays["cholesky"].flags.c_contiguous and arrays["train_inputs"].flags.c_contiguous
    factor = arrays["cholesky"]
    with torch.no_grad():
        gram = fitted.covar_module(fitted.train_inputs[0]).to_dense().numpy()
    noise = float(fitted.likelihood.noise.detach())
    assert float(arrays["noise_variance"]) == noise == inverse_posterior(fitted).noise_variance
    np.testing.assert_allclose(factor @ factor.T, gram + noise * np.eye(60), atol=1e-10)
    residual = fitted.train_targets.numpy() - float(arrays["mean_constant"])
    np.testing.assert_allclose((gram + noise * np.eye(60)) @ arrays["weights"], residual, atol=1e-8)


def test_zero_mean_is_the_default() -> None:
    x, y = torch.zeros(3, 2, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    x[:, 0] = torch.arange(3.0)
    assert float(inverse_posterior_arrays(InverseGP(x, y).double())["mean_constant"]) == 0.0
