"""Export of hand-built gpytorch models: the exported posterior against gpytorch's own predictions,
the stored tensors against gpytorch's covariance, and the refusal of unsupported models."""

from __future__ import annotations

import zlib

import numpy as np
import pytest
import safetensors.numpy
import torch
from gpytorch.kernels import MaternKernel, PeriodicKernel, RBFKernel, ScaleKernel
from gpytorch.means import ConstantMean, LinearMean, ZeroMean

from flatgp_torch.gp.export import export_posterior
from flatgp_torch.gp.posterior import load_posterior
from flatgp_torch.gp.posterior_file import SCHEMA_VERSION
from tests.helpers.gp_models import assert_matches_gpytorch, block, make_model


@pytest.mark.parametrize("profile", ["rbf", 0.5, 1.5, 2.5])
@pytest.mark.parametrize("layout", ["m1", "m2-shared", "m2-separate"])
def test_predict_matches_gpytorch(profile, layout, tmp_path):
    rng = np.random.default_rng(zlib.crc32(f"{profile}-{layout}".encode()))
    m = 1 if layout == "m1" else 2
    n = 2
    alpha = block(profile, n, scaled=True)
    if layout == "m2-separate":
        beta = [block(profile, None, scaled=False), block(profile, n, scaled=True)]
    else:
        beta = block(profile, None, scaled=True)
    mean = ConstantMean() if layout != "m2-shared" else ZeroMean()
    model = make_model(rng, n=n, m=m, alpha_kernel=alpha, beta_kernel=beta, mean=mean)
    posterior = load_posterior(export_posterior(model, tmp_path / "p.safetensors"))
    assert (posterior.state_dim, posterior.num_inputs, posterior.num_train) == (n, m, 60)
    assert_matches_gpytorch(model, posterior, rng)


def test_active_dims_of_block_kernels(tmp_path, rng):
    alpha = ScaleKernel(RBFKernel(ard_num_dims=2, active_dims=[0, 2]))
    beta = MaternKernel(nu=1.5, active_dims=[1])
    model = make_model(rng, n=3, alpha_kernel=alpha, beta_kernel=beta)
    posterior = load_posterior(export_posterior(model, tmp_path / "p.safetensors"))
    assert_matches_gpytorch(model, posterior, rng)


def test_round_trip_of_tensors_against_gpytorch_covariance(tmp_path, rng):
    model = make_model(rng, N=50, mean=ConstantMean())
    path = export_posterior(model, tmp_path / "p.safetensors", metadata={"run": "abc", "seed": 3})
    tensors = safetensors.numpy.load_file(path)
    x, y = model.train_inputs[0], model.train_targets
    with torch.no_grad():
        gram = model.covar_module(x).to_dense() + model.likelihood.noise * torch.eye(
            50, dtype=x.dtype
        )
        residual = y - model.mean_module(x)
    np.testing.assert_array_equal(tensors["train_inputs"], x.numpy())
    np.testing.assert_allclose(
        tensors["cholesky_factor"], np.linalg.cholesky(gram.numpy()), rtol=1e-10, atol=1e-12
    )
    np.testing.assert_allclose(
        tensors["weights"], np.linalg.solve(gram.numpy(), residual.numpy()), rtol=1e-8
    )
    posterior = load_posterior(path)
    assert posterior.metadata["user"] == {"run": "abc", "seed": 3}
    assert posterior.metadata["schema_version"] == SCHEMA_VERSION
    assert posterior.metadata["cholesky"] == {"jitter": 0.0}
    assert not list(tmp_path.glob(".*.tmp")), "atomic write left a temporary file"


def test_jitter_is_escalated_and_recorded(tmp_path, rng):
    model = make_model(rng, N=40)
    x = model.train_inputs[0].clone()
    x[1] = x[0]  # duplicate input: K is singular without noise
    model.set_train_data(x, model.train_targets, strict=True)
    model.likelihood.noise_covar.raw_noise_constraint.lower_bound.fill_(0.0)
    model.likelihood.noise = 0.0
    posterior = load_posterior(export_posterior(model, tmp_path / "p.safetensors"))
    assert posterior.metadata["cholesky"]["jitter"] > 0.0


def test_unsupported_kernels_are_refused_with_the_supported_list(tmp_path, rng):
    for alpha, name in [
        (PeriodicKernel(), "PeriodicKernel"),
        (ScaleKernel(ScaleKernel(RBFKernel())), r"ScaleKernel\(ScaleKernel\)"),
    ]:
        model = make_model(rng, alpha_kernel=alpha)
        with pytest.raises(
            ValueError,
            match=rf"alpha_kernel: unsupported block kernel {name}; supported: RBFKernel, MaternKernel\(nu=0.5\)",
        ):
            export_posterior(model, tmp_path / "p.safetensors")
    assert not (tmp_path / "p.safetensors").exists()


def test_unsupported_models_are_refused(tmp_path, rng):
    with pytest.raises(TypeError, match="unsupported mean module LinearMean"):
        export_posterior(make_model(rng, mean=LinearMean(3)), tmp_path / "p.safetensors")
    batched = make_model(rng)
    batched.train_inputs = (batched.train_inputs[0].expand(2, -1, -1),)
    with pytest.raises(ValueError, match="non-batched model"):
        export_posterior(batched, tmp_path / "p.safetensors")
    with pytest.raises(ValueError, match="N=60 training points, more than max_cholesky_size=50"):
        export_posterior(make_model(rng), tmp_path / "p.safetensors", max_cholesky_size=50)
    with_nan = make_model(rng)
    with_nan.train_targets[7] = float("nan")
    with pytest.raises(ValueError, match="NaN or inf \\(first at row 7\\)"):
        export_posterior(with_nan, tmp_path / "p.safetensors")
    with pytest.raises(TypeError, match="metadata must be JSON-serialisable"):
        export_posterior(make_model(rng), tmp_path / "p.safetensors", metadata={"x": object()})


def test_fitted_control_affine_gp_matches_gpytorch(tmp_path, rng):
    from flatgp_torch.gp.fit import fit_gp
    from flatgp_torch.gp.model import ControlAffineGP

    x = rng.uniform(-2, 2, (80, 3))
    y = np.sin(x[:, 0]) + (1.5 + np.cos(x[:, 1])) * x[:, 2] + 0.05 * rng.standard_normal(80)
    model, _ = fit_gp(ControlAffineGP(x, y), iterations=15, lr=0.1, progress=False)
    posterior = load_posterior(export_posterior(model, tmp_path / "p.safetensors"))
    assert_matches_gpytorch(model, posterior, rng)


def test_float32_model_is_exported_in_float64(tmp_path, rng):
    import copy

    from flatgp_torch.gp.model import ControlAffineGP

    x = rng.uniform(-2, 2, (50, 3))
    y = np.sin(x[:, 0]) + x[:, 2]
    model = ControlAffineGP(
        torch.tensor(x, dtype=torch.float32), torch.tensor(y, dtype=torch.float32)
    )
    posterior = load_posterior(export_posterior(model, tmp_path / "p.safetensors"))
    assert posterior.metadata["num_train"] == 50
    assert_matches_gpytorch(copy.deepcopy(model).double(), posterior, rng)


def test_the_default_size_limit_is_the_shared_max_cholesky_size(tmp_path) -> None:
    from flatgp_torch.gp.defaults import MAX_CHOLESKY_SIZE
    from flatgp_torch.gp.model import ControlAffineGP

    rng = np.random.default_rng(11)
    x = torch.from_numpy(rng.uniform(-1, 1, (MAX_CHOLESKY_SIZE + 1, 3)))
    model = ControlAffineGP(x, x[:, 0].clone())
    message = f"more than max_cholesky_size={MAX_CHOLESKY_SIZE}"
    with pytest.raises(ValueError, match=message):
        export_posterior(model, tmp_path / "p.safetensors")
    assert not (tmp_path / "p.safetensors").exists()
