"""ControlAffineKernel against gpytorch's kernel harness, hand-written formulas and gpytorch models."""

from __future__ import annotations

import doctest
import pickle
import unittest

import gpytorch
import numpy as np
import pytest
import torch
from gpytorch.kernels import MaternKernel, RBFKernel, ScaleKernel
from gpytorch.test.base_kernel_test_case import BaseKernelTestCase
from hypothesis import given, settings
from hypothesis import strategies as st

import flatgp_torch.gp.kernels
from flatgp_torch.gp.kernels import ControlAffineKernel
from tests.helpers.budget import examples

DTYPE = torch.float64


NO_BATCH = torch.Size([])


def scaled_rbf(batch_shape=NO_BATCH, ard_num_dims=None, active_dims=None) -> ScaleKernel:
    base = RBFKernel(ard_num_dims=ard_num_dims, batch_shape=batch_shape, active_dims=active_dims)
    return ScaleKernel(base, batch_shape=batch_shape).to(DTYPE)


def numpy_rbf(z1: np.ndarray, z2: np.ndarray, lengthscale, outputscale: float) -> np.ndarray:
    r"""Hand-written :math:`s \exp(-\tfrac12 \|(z - z') / \ell\|^2)`."""
    d = (z1[:, None, :] - z2[None, :, :]) / np.asarray(lengthscale)
    return outputscale * np.exp(-0.5 * np.sum(d**2, axis=-1))


def set_rbf(kernel: ScaleKernel, lengthscale, outputscale) -> ScaleKernel:
    kernel.base_kernel.lengthscale = torch.as_tensor(lengthscale, dtype=DTYPE)
    kernel.outputscale = torch.as_tensor(outputscale, dtype=DTYPE)
    return kernel


def random_inputs(generator: torch.Generator, *shape: int) -> torch.Tensor:
    return torch.randn(*shape, generator=generator, dtype=DTYPE)


class TestControlAffineKernelHarness(BaseKernelTestCase, unittest.TestCase):
    """gpytorch's own kernel test-suite (active_dims, batches, diag, getitem, pickling, dtypes)."""

    def create_kernel_no_ard(self, **kwargs):
        batch_shape = kwargs.pop("batch_shape", torch.Size([]))
        return ControlAffineKernel(
            scaled_rbf(batch_shape), scaled_rbf(batch_shape), num_inputs=1, **kwargs
        ).to(torch.get_default_dtype())

    def create_kernel_ard(self, num_dims, **kwargs):
        batch_shape = kwargs.pop("batch_shape", torch.Size([]))
        ard = num_dims - 1
        return ControlAffineKernel(
            scaled_rbf(batch_shape, ard_num_dims=ard),
            scaled_rbf(batch_shape, ard_num_dims=ard),
            num_inputs=1,
            **kwargs,
        ).to(torch.get_default_dtype())


@pytest.mark.parametrize("shared", [True, False])
def test_values_match_hand_written_formula_for_two_inputs(shared: bool) -> None:
    g = torch.Generator().manual_seed(1)
    x1, x2 = random_inputs(g, 7, 5), random_inputs(g, 4, 5)  # n = 3, m = 2
    alpha = set_rbf(scaled_rbf(ard_num_dims=3), [[0.7, 1.3, 2.0]], 1.7)
    betas = [set_rbf(scaled_rbf(ard_num_dims=3), [[1.1, 0.4, 0.9]], 0.3)]
    if not shared:
        betas.append(set_rbf(scaled_rbf(ard_num_dims=3), [[2.5, 1.0, 0.6]], 2.2))
    kernel = ControlAffineKernel(alpha, betas if not shared else betas[0], num_inputs=2).to(DTYPE)

    a, b = x1.numpy(), x2.numpy()
    expected = numpy_rbf(a[:, :3], b[:, :3], [0.7, 1.3, 2.0], 1.7)
    beta_params = [([1.1, 0.4, 0.9], 0.3), ([2.5, 1.0, 0.6], 2.2)]
    for j in range(2):
        lengthscale, outputscale = beta_params[0 if shared else j]
        k_beta = numpy_rbf(a[:, :3], b[:, :3], lengthscale, outputscale)
        expected = expected + a[:, 3 + j, None] * k_beta * b[None, :, 3 + j]
        np.testing.assert_allclose(
            kernel.beta_covar(x1, x2)[j].detach().numpy(), k_beta, rtol=1e-12
        )
    np.testing.assert_allclose(kernel(x1, x2).to_dense().detach().numpy(), expected, rtol=1e-12)
    assert kernel.beta_covar(x1, x2).shape == (2, 7, 4)
    assert kernel.shared_beta is shared
    assert kernel.beta_kernel_for(1) is kernel.beta_kernels[0 if shared else 1]


def test_diag_equals_diagonal_of_full_matrix() -> None:
    g = torch.Generator().manual_seed(2)
    x = random_inputs(g, 3, 6, 4)  # batch 3, n = 2, m = 2
    kernel = ControlAffineKernel(
        scaled_rbf(), [scaled_rbf(), ScaleKernel(MaternKernel(nu=1.5))], num_inputs=2
    ).to(DTYPE)
    full = kernel(x).to_dense()
    torch.testing.assert_close(kernel(x, diag=True), full.diagonal(dim1=-2, dim2=-1))
    torch.testing.assert_close(
        kernel.beta_covar(x, diag=True), kernel.beta_covar(x).diagonal(dim1=-2, dim2=-1)
    )
    default_outputscale = torch.nn.functional.softplus(torch.tensor(0.0, dtype=DTYPE))
    torch.testing.assert_close(
        kernel.alpha_covar(x, diag=True), default_outputscale.expand(3, 6).detach()
    )


def test_alpha_and_beta_blocks_respect_active_dims() -> None:
    g = torch.Generator().manual_seed(3)
    x = random_inputs(g, 5, 6)
    kernel = ControlAffineKernel(scaled_rbf(), scaled_rbf(), active_dims=[0, 2, 5]).to(DTYPE)
    plain = ControlAffineKernel(scaled_rbf(), scaled_rbf()).to(DTYPE)
    torch.testing.assert_close(kernel.alpha_covar(x), plain.alpha_covar(x[:, [0, 2, 5]]))
    torch.testing.assert_close(kernel.beta_covar(x), plain.beta_covar(x[:, [0, 2, 5]]))
    torch.testing.assert_close(kernel(x).to_dense(), plain(x[:, [0, 2, 5]]).to_dense())


def batched_kernel_with_active_dims() -> ControlAffineKernel:
    """alpha batch [3] on z[0] only, beta batch [3] on z[1] only, kernel on columns [0, 1, 3]."""
    alpha = scaled_rbf(torch.Size([3]), active_dims=[0])
    beta = scaled_rbf(torch.Size([3]), active_dims=[1])
    alpha.base_kernel.lengthscale = torch.tensor([0.5, 1.0, 2.0], dtype=DTYPE).view(3, 1, 1)
    alpha.outputscale = torch.tensor([1.0, 2.0, 3.0], dtype=DTYPE)
    beta.base_kernel.lengthscale = torch.tensor([1.5, 0.7, 0.3], dtype=DTYPE).view(3, 1, 1)
    beta.outputscale = torch.tensor([0.2, 0.4, 0.8], dtype=DTYPE)
    return ControlAffineKernel(alpha, beta, active_dims=[0, 1, 3]).to(DTYPE)


def expected_batched(x: np.ndarray, i: int) -> np.ndarray:
    z0, z1, u = x[:, [0]], x[:, [1]], x[:, 3]
    k_alpha = numpy_rbf(z0, z0, [[0.5, 1.0, 2.0][i]], [1.0, 2.0, 3.0][i])
    k_beta = numpy_rbf(z1, z1, [[1.5, 0.7, 0.3][i]], [0.2, 0.4, 0.8][i])
    return k_alpha + u[:, None] * k_beta * u[None, :]


def test_getitem_with_batched_sub_kernels_and_active_dims() -> None:
    g = torch.Generator().manual_seed(4)
    x = random_inputs(g, 6, 4)
    kernel = batched_kernel_with_active_dims()
    assert kernel.batch_shape == torch.Size([3])
    full = kernel(x).to_dense()
    for i in range(3):
        expected = expected_batched(x.numpy(), i)
        np.testing.assert_allclose(full[i].detach().numpy(), expected, rtol=1e-12)
        np.testing.assert_allclose(kernel[i](x).to_dense().detach().numpy(), expected, rtol=1e-12)
    sliced = kernel[1:]
    assert sliced.batch_shape == torch.Size([2])
    np.testing.assert_allclose(
        sliced(x).to_dense()[1].detach().numpy(), expected_batched(x.numpy(), 2)
    )
    assert kernel[2].alpha_kernel.base_kernel.active_dims.tolist() == [0]
    assert kernel[2].active_dims.tolist() == [0, 1, 3]


def test_getitem_broadcasts_unbatched_and_batched_sub_kernels() -> None:
    g = torch.Generator().manual_seed(5)
    x = random_inputs(g, 5, 3)
    alpha = scaled_rbf(torch.Size([2]))
    alpha.outputscale = torch.tensor([1.0, 4.0], dtype=DTYPE)
    kernel = ControlAffineKernel(alpha, scaled_rbf()).to(DTYPE)
    reference = ControlAffineKernel(set_rbf(scaled_rbf(), 1.0, 4.0).to(DTYPE), scaled_rbf()).to(
        DTYPE
    )
    reference.beta_kernels[0].load_state_dict(kernel.beta_kernels[0].state_dict())
    reference.alpha_kernel.base_kernel.lengthscale = alpha.base_kernel.lengthscale[1]
    torch.testing.assert_close(kernel[1](x).to_dense(), reference(x).to_dense())


def test_expand_batch_keeps_values_and_active_dims() -> None:
    g = torch.Generator().manual_seed(6)
    x = random_inputs(g, 4, 5, 4)
    kernel = ControlAffineKernel(
        scaled_rbf(active_dims=[0, 2]), scaled_rbf(ard_num_dims=3), active_dims=[0, 1, 2, 3]
    ).to(DTYPE)
    expanded = kernel.expand_batch(torch.Size([4]))
    assert expanded.batch_shape == torch.Size([4])
    assert expanded.alpha_kernel.base_kernel.active_dims.tolist() == [0, 2]
    torch.testing.assert_close(expanded(x).to_dense(), kernel(x).to_dense())
    torch.testing.assert_close(expanded[3](x[3]).to_dense(), kernel(x[3]).to_dense())
    assert kernel.expand_batch(torch.Size([])) is kernel
    with pytest.raises(ValueError, match="cannot expand"):
        batched_kernel_with_active_dims().expand_batch(torch.Size([2]))
    with pytest.raises(ValueError, match="cannot expand"):
        batched_kernel_with_active_dims().expand_batch(torch.Size([]))


class _ExactGP(gpytorch.models.ExactGP):
    def __init__(self, x, y, likelihood, kernel):
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean()
        self.covar_module = kernel

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def test_batch_mode_exact_gp_equals_independent_models() -> None:
    g = torch.Generator().manual_seed(7)
    x, y, x_test = random_inputs(g, 3, 20, 4), random_inputs(g, 3, 20), random_inputs(g, 3, 9, 4)
    kernel = batched_kernel_with_active_dims()
    likelihood = gpytorch.likelihoods.GaussianLikelihood(batch_shape=torch.Size([3])).to(DTYPE)
    likelihood.noise = torch.tensor([0.01, 0.1, 0.5], dtype=DTYPE).view(3, 1)
    batched = _ExactGP(x, y, likelihood, kernel).eval()
    with torch.no_grad(), gpytorch.settings.max_cholesky_size(10_000):
        joint = batched(x_test)
        for i in range(3):
            single_likelihood = gpytorch.likelihoods.GaussianLikelihood().to(DTYPE)
            single_likelihood.noise = likelihood.noise[i]
            single = _ExactGP(x[i], y[i], single_likelihood, kernel[i]).eval()
            prediction = single(x_test[i])
            torch.testing.assert_close(joint.mean[i], prediction.mean)
            torch.testing.assert_close(joint.covariance_matrix[i], prediction.covariance_matrix)


class _SVGP(gpytorch.models.ApproximateGP):
    def __init__(self, inducing_points, kernel):
        distribution = gpytorch.variational.CholeskyVariationalDistribution(
            inducing_points.size(-2)
        )
        strategy = gpytorch.variational.VariationalStrategy(
            self, inducing_points, distribution, learn_inducing_locations=True
        )
        super().__init__(strategy)
        self.mean_module = gpytorch.means.ZeroMean()
        self.covar_module = kernel

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def test_inside_approximate_gp_with_inducing_points() -> None:
    g = torch.Generator().manual_seed(8)
    x = random_inputs(g, 200, 3)
    y = torch.sin(2 * x[:, 0]) + (1.0 + 0.5 * torch.cos(x[:, 1])) * x[:, 2]
    model = _SVGP(x[:25].clone(), ControlAffineKernel(scaled_rbf(), scaled_rbf())).to(DTYPE)
    likelihood = gpytorch.likelihoods.GaussianLikelihood().to(DTYPE)
    elbo = gpytorch.mlls.VariationalELBO(likelihood, model, num_data=200)
    optimizer = torch.optim.Adam([*model.parameters(), *likelihood.parameters()], lr=0.05)
    model.train()
    likelihood.train()
    losses = []
    for _ in range(40):
        optimizer.zero_grad()
        loss = -elbo(model(x), y)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] - 0.3
    model.eval()
    with torch.no_grad():
        prediction = model(x)
    assert prediction.mean.shape == (200,)
    assert torch.sqrt(torch.mean((prediction.mean - y) ** 2)) < 0.5 * y.std()


def test_pickle_round_trip_preserves_values() -> None:
    g = torch.Generator().manual_seed(9)
    x = random_inputs(g, 6, 4)
    kernel = batched_kernel_with_active_dims()
    restored = pickle.loads(pickle.dumps(kernel))
    torch.testing.assert_close(restored(x).to_dense(), kernel(x).to_dense())
    assert restored[0].active_dims.tolist() == [0, 1, 3]


def test_priors_of_sub_kernels_are_registered() -> None:
    alpha = ScaleKernel(RBFKernel(lengthscale_prior=gpytorch.priors.GammaPrior(3.0, 6.0)))
    kernel = ControlAffineKernel(alpha, scaled_rbf())
    names = [name for name, *_ in kernel.named_priors()]
    assert names == ["alpha_kernel.base_kernel.lengthscale_prior"]
    assert kernel.is_stationary is False


@settings(max_examples=examples(25), deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    num_points=st.integers(2, 30),
    num_inputs=st.integers(1, 3),
    log_lengthscales=st.tuples(st.floats(-2, 2), st.floats(-2, 2)),
    log_outputscales=st.tuples(st.floats(-3, 3), st.floats(-3, 3)),
)
def test_gram_matrix_is_positive_semidefinite(
    seed, num_points, num_inputs, log_lengthscales, log_outputscales
) -> None:
    g = torch.Generator().manual_seed(seed)
    x = random_inputs(g, num_points, 2 + num_inputs)
    alpha = set_rbf(scaled_rbf(), np.exp(log_lengthscales[0]), np.exp(log_outputscales[0]))
    beta = set_rbf(scaled_rbf(), np.exp(log_lengthscales[1]), np.exp(log_outputscales[1]))
    kernel = ControlAffineKernel(alpha, beta, num_inputs=num_inputs).to(DTYPE)
    gram = kernel(x).to_dense()
    torch.testing.assert_close(gram, gram.mT)
    eigenvalues = torch.linalg.eigvalsh(gram)
    assert eigenvalues.min() >= -1e-10 * max(1.0, eigenvalues.max().item())


def test_bad_arguments_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match="num_inputs"):
        ControlAffineKernel(scaled_rbf(), scaled_rbf(), num_inputs=0)
    with pytest.raises(ValueError, match="beta_kernel must be one kernel or num_inputs=3"):
        ControlAffineKernel(scaled_rbf(), [scaled_rbf(), scaled_rbf()], num_inputs=3)
    with pytest.raises(TypeError, match="alpha_kernel"):
        ControlAffineKernel(lambda z: z, scaled_rbf())
    with pytest.raises(TypeError, match=r"beta_kernel\[1\]"):
        ControlAffineKernel(scaled_rbf(), [scaled_rbf(), "rbf"], num_inputs=2)
    with pytest.raises(TypeError, match="batch_shape"):
        ControlAffineKernel(scaled_rbf(), scaled_rbf(), batch_shape=torch.Size([2]))
    kernel = ControlAffineKernel(scaled_rbf(), scaled_rbf(), num_inputs=2)
    with pytest.raises(ValueError, match="got 2 columns"):
        kernel(torch.randn(4, 2)).to_dense()
    with pytest.raises(IndexError, match="j=2"):
        kernel.beta_kernel_for(2)


def test_docstring_example_runs() -> None:
    result = doctest.testmod(flatgp_torch.gp.kernels, raise_on_error=True)
    assert result.attempted > 0


def test_beta_kernel_is_the_shared_block_or_an_error_naming_beta_kernels() -> None:
    shared = ControlAffineKernel(RBFKernel(), RBFKernel(), num_inputs=2)
    assert shared.beta_kernel is shared.beta_kernels[0] is shared.beta_kernel_for(1)
    separate = ControlAffineKernel(RBFKernel(), [RBFKernel(), RBFKernel()], num_inputs=2)
    with pytest.raises(AttributeError, match=r"2 separate beta kernels.*beta_kernels\[j\]"):
        _ = separate.beta_kernel
    assert not hasattr(separate, "beta_kernel")
    with pytest.raises(AttributeError, match="no attribute 'not_a_kernel'"):
        _ = separate.not_a_kernel
