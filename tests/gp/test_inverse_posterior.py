"""The numpy inverse posterior against gpytorch: mean/variance of its eval-mode prediction, the
derivative's mean by autograd of that prediction, the derivative's variance and its covariance with
g from a derivative GP built by autograd of gpytorch's own kernel, and finite differences."""

from __future__ import annotations

import gpytorch
import numpy as np
import pytest
import torch
from gpytorch.kernels import RBFKernel, ScaleKernel
from gpytorch.means import ConstantMean
from hypothesis import given, settings
from hypothesis import strategies as st

from flatgp_torch.gp.inverse_posterior import InversePosterior
from tests.helpers.budget import examples
from tests.helpers.gp_models import BIG


class PlainGP(gpytorch.models.ExactGP):
    """An ExactGP written here, independent of flatgp_torch.gp.inverse_model."""

    def __init__(self, x, y):
        super().__init__(x, y, gpytorch.likelihoods.GaussianLikelihood())
        self.mean_module = ConstantMean()
        self.covar_module = ScaleKernel(RBFKernel(ard_num_dims=x.shape[-1]))

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def _model(seed: int, n: int = 3, num_train: int = 40) -> PlainGP:
    rng = np.random.default_rng(seed)
    x = torch.from_numpy(rng.uniform(-2.0, 2.0, (num_train, n + 1)))
    y = torch.sin(x[:, -1] * x[:, 0]) + 0.3 * x[:, 1] + 0.05 * torch.randn(num_train).double()
    model = PlainGP(x, y).double()
    model.covar_module.base_kernel.lengthscale = torch.from_numpy(rng.uniform(0.5, 2.0, n + 1))
    model.covar_module.outputscale = float(rng.uniform(0.5, 2.0))
    model.mean_module.constant = float(rng.normal())
    model.likelihood.noise = float(10 ** rng.uniform(-3, -1))
    model.eval()
    return model


def _runtime(model: PlainGP) -> InversePosterior:
    """The runtime built from the model with plain torch linear algebra (no flatgp export code)."""
    x, y = model.train_inputs[0], model.train_targets
    with torch.no_grad():
        gram = model.covar_module(x).to_dense() + model.likelihood.noise * torch.eye(len(x))
        factor = torch.linalg.cholesky(gram)
        weights = torch.linalg.solve(gram, y - model.mean_module.constant)
    return InversePosterior(
        x.numpy(),
        weights.numpy(),
        factor.numpy(),
        model.covar_module.base_kernel.lengthscale.detach().numpy().reshape(-1),
        float(model.covar_module.outputscale.detach()),
        float(model.mean_module.constant.detach()),
    )


def _derivative_gp(model: PlainGP, query: torch.Tensor) -> tuple[float, float, float]:
    """(Var[dg/dv], Cov[g, dg/dv], E[dg/dv]) of the derivative process, every kernel derivative by
    autograd of gpytorch's kernel: d/dv' d/dv k(x, x'), d/dv k(x, X)."""
    x, y = model.train_inputs[0], model.train_targets
    kernel = model.covar_module

    def k(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return kernel(a.unsqueeze(0), b.unsqueeze(0)).to_dense()[0, 0]

    def dk_dv(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.autograd.functional.jacobian(lambda q: k(q, b), a, create_graph=True)[-1]

    prior = torch.autograd.functional.jacobian(lambda b: dk_dv(query, b), query)[-1]
    cross = torch.stack([dk_dv(query, xi) for xi in x]).detach()
    kx = kernel(query.unsqueeze(0), x).to_dense()[0].detach()
    with torch.no_grad():
        gram = kernel(x).to_dense() + model.likelihood.noise * torch.eye(len(x))
        solved = torch.linalg.solve(gram, torch.stack([cross, kx], dim=1))
        mean = cross @ torch.linalg.solve(gram, y - model.mean_module.constant)
    return float(prior - cross @ solved[:, 0]), float(-kx @ solved[:, 0]), float(mean)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mean_variance_and_derivatives_equal_gpytorch(seed: int) -> None:
    model = _model(seed)
    runtime = _runtime(model)
    queries = torch.from_numpy(np.random.default_rng(100 + seed).uniform(-2.0, 2.0, (5, 4)))
    with torch.no_grad(), gpytorch.settings.max_cholesky_size(BIG):
        reference = model(queries)
    batch = runtime.predict(queries[:, :3].numpy(), queries[:, 3].numpy())
    np.testing.assert_allclose(batch.mean, reference.mean.numpy(), atol=1e-9)
    np.testing.assert_allclose(batch.variance, reference.variance.numpy(), atol=1e-9)
    for i, query in enumerate(queries):
        with gpytorch.settings.max_cholesky_size(BIG):
            gradient = torch.autograd.functional.jacobian(
                lambda q: model(q.unsqueeze(0)).mean[0], query
            )
        derivative_variance, covariance, derivative_mean = _derivative_gp(model, query)
        one = runtime.predict(query[:3].numpy(), float(query[3]))  # the per-step path
        assert one.mean == pytest.approx(float(reference.mean[i]), abs=1e-9)
        assert one.variance == pytest.approx(float(reference.variance[i]), abs=1e-9)
        assert one.mean_derivative == pytest.approx(float(gradient[-1]), abs=1e-8)
        assert one.mean_derivative == pytest.approx(derivative_mean, abs=1e-8)
        assert one.derivative_variance == pytest.approx(derivative_variance, abs=1e-8)
        assert one.covariance == pytest.approx(covariance, abs=1e-8)
        assert batch.derivative_variance[i] == pytest.approx(derivative_variance, abs=1e-8)


@settings(max_examples=examples(20), deadline=None)
@given(seed=st.integers(0, 10_000), step=st.sampled_from([1e-4, 1e-5]))
def test_mean_derivative_matches_finite_differences(seed: int, step: float) -> None:
    runtime = _runtime(_model(seed % 7, num_train=25))
    rng = np.random.default_rng(seed)
    z, v = rng.uniform(-2.0, 2.0, 3), float(rng.uniform(-2.0, 2.0))
    central = (runtime.predict(z, v + step).mean - runtime.predict(z, v - step).mean) / (2 * step)
    assert runtime.predict(z, v).mean_derivative == pytest.approx(central, rel=1e-5, abs=1e-6)


def test_derivative_variance_is_the_variance_of_the_difference_quotient_in_the_limit() -> None:
    r"""Var[(g(v+h) - g(v-h)) / 2h] -> Var[dg/dv] as h -> 0, the difference quotient's variance
    computed from gpytorch's joint posterior covariance of the two points."""
    model = _model(4)
    runtime = _runtime(model)
    query = torch.tensor([0.3, -0.4, 1.1, 0.7], dtype=torch.float64)
    step = 1e-4
    pair = torch.stack([query, query]).clone()
    pair[0, -1] += step
    pair[1, -1] -= step
    with torch.no_grad(), gpytorch.settings.max_cholesky_size(BIG):
        cov = model(pair).covariance_matrix
    quotient = float(cov[0, 0] + cov[1, 1] - 2 * cov[0, 1]) / (2 * step) ** 2
    predicted = runtime.predict(query[:3].numpy(), float(query[3])).derivative_variance
    assert predicted == pytest.approx(quotient, rel=1e-3)


def test_one_query_equals_its_row_of_a_batch() -> None:
    """The per-step path (one query, Python floats) against the batched one."""
    runtime = _runtime(_model(6))
    rng = np.random.default_rng(6)
    z, v = rng.uniform(-2.0, 2.0, (20, 3)), rng.uniform(-2.0, 2.0, 20)
    batch = runtime.predict(z, v)
    for i in range(20):
        one = runtime.predict(z[i], float(v[i]))
        for name, value in vars(one).items():
            assert type(value) is float
            assert value == pytest.approx(getattr(batch, name)[i], rel=1e-12, abs=1e-14)


def test_one_query_and_batch_shapes() -> None:
    runtime = _runtime(_model(5))
    one = runtime.predict(np.zeros(3), 0.0)
    assert all(np.ndim(value) == 0 for value in vars(one).values())
    batch = runtime.predict(np.zeros((4, 3)), np.zeros(4))
    assert all(np.shape(value) == (4,) for value in vars(batch).values())
    assert runtime.state_dim == 3 and runtime.num_train == 40


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"weights": np.zeros(3)}, "weights"),
        ({"cholesky": np.ones((2, 2))}, "lower triangular"),
        ({"lengthscale": np.array([1.0, -1.0])}, "lengthscale"),
        ({"outputscale": 0.0}, "outputscale"),
        ({"train_inputs": np.full((2, 2), np.nan)}, "finite"),
        ({"noise_variance": -1.0}, "noise_variance"),
    ],
)
def test_rejects_inconsistent_arrays(change: dict, message: str) -> None:
    arrays = {
        "train_inputs": np.zeros((2, 2)),
        "weights": np.zeros(2),
        "cholesky": np.eye(2),
        "lengthscale": np.ones(2),
        "outputscale": 1.0,
    }
    with pytest.raises(ValueError, match=message):
        InversePosterior(**{**arrays, **change})
