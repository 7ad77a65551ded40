"""AffineMean against hand-written affine functions and the systems' own numpy alpha/beta."""

from __future__ import annotations

import dataclasses
import doctest
import json
from typing import ClassVar

import gpytorch
import numpy as np
import pytest
import torch

import flatgp_torch.gp.means
from flatgp_torch.gp.kernels import ControlAffineKernel
from flatgp_torch.gp.means import AffineMean

DTYPE = torch.float64


@dataclasses.dataclass(frozen=True)
class _ToyParams:
    gain: float = 2.0
    offset: float = -1.0


class _ToySystem:
    """Stand-in with the FlatSystem attributes AffineMean.from_system uses (n = 2, m = 1)."""

    name: ClassVar[str] = "toy"
    num_inputs: ClassVar[int] = 1

    def __init__(self) -> None:
        self.params = _ToyParams()

    def alpha(self, z):
        return self.params.offset * z[..., 0] + z[..., 1] ** 2

    def beta(self, z):
        return self.params.gain + 0.0 * z[..., 0]


def test_single_input_mean_is_alpha_plus_beta_u() -> None:
    x = torch.randn(3, 8, 4, dtype=DTYPE)  # batch 3, n = 3, m = 1
    mean = AffineMean(lambda z: torch.sin(z[..., 0]) * z[..., 2], lambda z: torch.exp(z[..., 1]))
    xn = x.numpy()
    expected = np.sin(xn[..., 0]) * xn[..., 2] + np.exp(xn[..., 1]) * xn[..., 3]
    np.testing.assert_allclose(mean(x).numpy(), expected, rtol=1e-14)


def test_multi_input_mean_sums_over_inputs() -> None:
    x = torch.randn(10, 4, dtype=DTYPE)  # n = 2, m = 2
    mean = AffineMean(
        lambda z: z[..., 0] * z[..., 1],
        lambda z: torch.stack([torch.cos(z[..., 0]), 1.0 + z[..., 1] ** 2], dim=-1),
        num_inputs=2,
    )
    xn = x.numpy()
    expected = xn[:, 0] * xn[:, 1] + np.cos(xn[:, 0]) * xn[:, 2] + (1 + xn[:, 1] ** 2) * xn[:, 3]
    np.testing.assert_allclose(mean(x).numpy(), expected, rtol=1e-14)


def test_gradient_with_respect_to_inputs_is_beta() -> None:
    x = torch.randn(6, 3, dtype=DTYPE, requires_grad=True)
    mean = AffineMean(lambda z: z[..., 0] ** 3, lambda z: torch.tanh(z[..., 1]))
    mean(x).sum().backward()
    z = x.detach()
    torch.testing.assert_close(x.grad[:, 2], torch.tanh(z[:, 1]))
    torch.testing.assert_close(x.grad[:, 0], 3 * z[:, 0] ** 2)


def test_from_system_stand_in_records_spec() -> None:
    mean = AffineMean.from_system(_ToySystem())
    assert mean.spec == {"system": "toy", "params": {"gain": 2.0, "offset": -1.0}}
    json.dumps(mean.spec)
    x = torch.tensor([[1.0, 2.0, 0.5]], dtype=DTYPE)
    torch.testing.assert_close(mean(x), torch.tensor([-1.0 + 4.0 + 2.0 * 0.5], dtype=DTYPE))


def test_from_real_nominal_system_matches_its_numpy_flat_input() -> None:
    systems = pytest.importorskip("flatgp_torch.systems")
    system = systems.make_system("quadrotor_1d", variant="nominal")
    mean = AffineMean.from_system(system)
    assert mean.spec["system"] == "quadrotor_1d"
    assert mean.spec["params"] == dataclasses.asdict(system.params)
    rng = np.random.default_rng(0)
    z = rng.normal(size=(20, system.flat_order))
    u = rng.uniform(0.5, 2.0, size=20)
    x = torch.as_tensor(np.column_stack([z, u]))
    np.testing.assert_allclose(mean(x).numpy(), system.flat_input(z, u), rtol=1e-12)


def test_exact_gp_far_from_data_reverts_to_the_affine_prior_mean() -> None:
    torch.manual_seed(0)
    x = torch.randn(15, 3, dtype=DTYPE)
    y = torch.randn(15, dtype=DTYPE)
    mean = AffineMean(lambda z: 3.0 + z[..., 0], lambda z: 0.5 * z[..., 1])

    class Model(gpytorch.models.ExactGP):
        def __init__(self):
            super().__init__(x, y, gpytorch.likelihoods.GaussianLikelihood().to(DTYPE))
            self.mean_module = mean
            self.covar_module = ControlAffineKernel(
                gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel()),
                gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel()),
            )

        def forward(self, inputs):
            return gpytorch.distributions.MultivariateNormal(
                self.mean_module(inputs), self.covar_module(inputs)
            )

    model = Model().to(DTYPE).eval()
    far = torch.tensor([[50.0, 60.0, 2.0]], dtype=DTYPE)
    with torch.no_grad():
        prediction = model(far).mean
    torch.testing.assert_close(
        prediction, torch.tensor([3.0 + 50.0 + 0.5 * 60.0 * 2.0], dtype=DTYPE)
    )


def test_bad_arguments_raise_clear_errors() -> None:
    with pytest.raises(TypeError, match="alpha_fn must be callable"):
        AffineMean(1.0, lambda z: z)
    with pytest.raises(TypeError, match="beta_fn must be callable"):
        AffineMean(lambda z: z, None)
    with pytest.raises(ValueError, match="num_inputs"):
        AffineMean(lambda z: z, lambda z: z, num_inputs=0)
    with pytest.raises(TypeError, match="JSON-serialisable"):
        AffineMean(lambda z: z, lambda z: z, spec={"system": object()})
    with pytest.raises(TypeError, match="dataclass"):
        AffineMean.from_system(type("S", (), {"name": "s", "num_inputs": 1, "params": {}})())
    mean = AffineMean(lambda z: z[..., 0], lambda z: z, num_inputs=2)
    with pytest.raises(ValueError, match=r"beta_fn returned shape \(4, 1\), expected \(4, 2\)"):
        mean(torch.randn(4, 3))
    with pytest.raises(ValueError, match="got 2 columns"):
        mean(torch.randn(4, 2))
    with pytest.raises(ValueError, match="alpha_fn returned shape"):
        AffineMean(lambda z: z, lambda z: z[..., 0])(torch.randn(4, 3))


def test_docstring_example_runs() -> None:
    result = doctest.testmod(flatgp_torch.gp.means, raise_on_error=True)
    assert result.attempted > 0
