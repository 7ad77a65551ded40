"""One GP per flat output trained as one batch: each output equals its own fit_gp, the exported
file of all outputs against gpytorch's eval-mode predictions, the file's round trip and refusals."""

from __future__ import annotations

import subprocess
import sys

import gpytorch
import numpy as np
import pytest
import safetensors.numpy
import torch
from gpytorch.means import ConstantMean

from flatgp_torch.gp.export import export_posterior
from flatgp_torch.gp.fit import fit_gp
from flatgp_torch.gp.means import AffineMean
from flatgp_torch.gp.model import ControlAffineGP
from flatgp_torch.gp.multi_output import fit_multi_output
from flatgp_torch.gp.multi_output_posterior import MultiOutputPosterior, load_posterior
from flatgp_torch.gp.posterior import AffinePosterior
from flatgp_torch.gp.posterior import load_posterior as load_single_output
from flatgp_torch.gp.posterior_file import PosteriorFileError

N, NUM_FLAT, M, P = 40, 3, 2, 2


def _alpha_hat(z):
    return -0.5 * z[..., 0]


def _beta_hat(z):
    return torch.stack([1.0 + 0 * z[..., 0], 0.3 * z[..., 1]], dim=-1)


def _numpy_prior_mean(z):
    return -0.5 * z[:, 0], np.stack([np.ones(len(z)), 0.3 * z[:, 1]], axis=-1)


def data(rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    x = rng.uniform(-1.0, 1.0, size=(N, NUM_FLAT + M))
    z, u = x[:, :NUM_FLAT], x[:, NUM_FLAT:]
    v0 = np.sin(2 * z[:, 0]) + (1.0 + z[:, 1] ** 2) * u[:, 0] - 0.5 * u[:, 1]
    v1 = z[:, 2] * z[:, 0] + 0.3 * u[:, 0] + np.cos(z[:, 1]) * u[:, 1]
    y = np.stack([v0, v1], axis=-1) + 0.05 * rng.normal(size=(N, P))
    return torch.tensor(x), torch.tensor(y)


@pytest.fixture(scope="module")
def fitted():
    torch.manual_seed(0)
    train_x, train_y = data(np.random.default_rng(3))
    means = [AffineMean(_alpha_hat, _beta_hat, num_inputs=M), None]
    fit = fit_multi_output(
        train_x, train_y, num_inputs=M, mean_modules=means, iterations=15, restarts=3,
        seed=7, progress=False,
    )  # fmt: skip
    return train_x, train_y, means, fit


def test_each_output_equals_its_own_fit(fitted) -> None:
    """Same initialisation and restarts, Adam: the batched fit of all outputs and restarts gives
    each output the hyperparameters and losses of fit_gp on that output alone."""
    train_x, train_y, means, fit = fitted
    assert fit.final_loss.shape == (P, 3) and len(fit.models) == P
    for i in range(P):
        alone = ControlAffineGP(train_x, train_y[:, i], num_inputs=M, mean_module=means[i])
        _, record = fit_gp(alone, iterations=15, restarts=3, seed=7, progress=False)
        np.testing.assert_allclose(fit.final_loss[i], record.final_loss, rtol=1e-9, atol=1e-12)
        assert fit.best[i] == record.best
        batched = dict(fit.models[i].named_parameters())
        for name, parameter in alone.named_parameters():
            np.testing.assert_allclose(
                batched[name].detach().numpy(), parameter.detach().numpy(), rtol=1e-7, atol=1e-9
            )
    # the outputs really differ: their own data, their own hyperparameters
    lengthscales = [m.covar_module.alpha_kernel.base_kernel.lengthscale for m in fit.models]
    assert not torch.allclose(lengthscales[0], lengthscales[1])


def test_exported_file_matches_gpytorch_for_every_output(fitted, tmp_path, rng) -> None:
    _, _, _, fit = fitted
    path = export_posterior(fit.models, tmp_path / "p.safetensors", metadata={"run": "x"})
    posterior = load_posterior(path, prior_mean=[_numpy_prior_mean, None])
    assert isinstance(posterior, MultiOutputPosterior)
    assert (posterior.state_dim, posterior.num_inputs, posterior.num_outputs) == (NUM_FLAT, M, P)
    assert posterior.metadata["num_outputs"] == P and posterior.metadata["user"] == {"run": "x"}
    z = rng.uniform(-1.2, 1.2, size=(40, NUM_FLAT))
    u = rng.normal(size=(40, M))
    mean, var = posterior.predict(z, u)
    assert mean.shape == var.shape == (40, P)
    x = torch.tensor(np.concatenate([z, u], axis=-1))
    for i, model in enumerate(fit.models):
        with torch.no_grad(), gpytorch.settings.fast_pred_var(False):
            prediction = model(x)
        np.testing.assert_allclose(mean[:, i], prediction.mean.numpy(), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(var[:, i], prediction.variance.numpy(), rtol=1e-7, atol=1e-9)
    c, sigma = posterior.affine_form(z)
    assert c.shape == (40, P, M + 1) and sigma.shape == (40, P, M + 1, M + 1)
    u_bar = np.concatenate([np.ones((40, 1)), u], axis=-1)
    np.testing.assert_allclose(np.einsum("bpi,bi->bp", c, u_bar), mean, rtol=1e-12, atol=1e-12)
    c_one, sigma_one = posterior.affine_form(z[5])
    assert c_one.shape == (P, M + 1) and sigma_one.shape == (P, M + 1, M + 1)
    np.testing.assert_allclose(c_one, c[5], rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(sigma_one, sigma[5], rtol=1e-9, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(sigma) >= -1e-12)


def test_single_output_keeps_todays_posterior(tmp_path, rng) -> None:
    train_x, train_y = data(rng)
    fit = fit_multi_output(train_x, train_y[:, :1], num_inputs=M, iterations=5, progress=False)
    path = export_posterior(fit.models, tmp_path / "one.safetensors")  # a sequence of one
    alone = export_posterior(fit.models[0], tmp_path / "alone.safetensors")
    assert path.read_bytes() == alone.read_bytes()
    posterior, reference = load_posterior(path), load_single_output(path)
    assert type(posterior) is AffinePosterior
    z = rng.normal(size=(4, NUM_FLAT))
    for ours, theirs in zip(posterior.affine_form(z), reference.affine_form(z), strict=True):
        np.testing.assert_array_equal(ours, theirs)
    assert posterior.affine_form(z[0]).c.shape == (M + 1,)


def test_file_round_trip_checksum_and_refusals(fitted, tmp_path) -> None:
    _, _, _, fit = fitted
    path = export_posterior(fit.models, tmp_path / "p.safetensors")
    tensors = safetensors.numpy.load_file(path)
    assert {name.split(".")[1] for name in tensors} == {"0", "1"}
    np.testing.assert_array_equal(
        tensors["outputs.1.train_inputs"], fit.models[1].train_inputs[0].numpy()
    )
    with pytest.raises(PosteriorFileError, match=r"holds 2 flat outputs"):
        load_single_output(path)
    with pytest.raises(ValueError, match=r"no system spec|prior_mean"):
        load_posterior(path)  # output 0 has an AffineMean without a spec
    with pytest.raises(ValueError, match=r"prior_mean has 1 entries for 2 outputs"):
        load_posterior(path, prior_mean=[None])
    data_bytes = bytearray(path.read_bytes())
    data_bytes[-3] ^= 0x01
    tampered = tmp_path / "tampered.safetensors"
    tampered.write_bytes(bytes(data_bytes))
    with pytest.raises(PosteriorFileError, match="checksum mismatch"):
        load_posterior(tampered)


def test_fit_multi_output_refuses_bad_input(rng) -> None:
    train_x, train_y = data(rng)
    with pytest.raises(ValueError, match=r"mean_modules\[1\] has trainable parameters"):
        fit_multi_output(train_x, train_y, num_inputs=M, mean_modules=[None, ConstantMean()])
    with pytest.raises(ValueError, match=r"train_y \(N, p\)"):
        fit_multi_output(train_x, train_y[:, 0], num_inputs=M)
    with pytest.raises(ValueError, match="mean_modules has 1 entries for 2 outputs"):
        fit_multi_output(train_x, train_y, num_inputs=M, mean_modules=[None])


def test_runtime_never_imports_torch(fitted, tmp_path) -> None:
    _, _, _, fit = fitted
    path = export_posterior(fit.models[1:] * 2, tmp_path / "p.safetensors")
    code = (
        "import sys, numpy as np\n"
        "from flatgp_torch.gp.multi_output_posterior import load_posterior\n"
        f"posterior = load_posterior({str(path)!r})\n"
        "c, s = posterior.affine_form(np.zeros(3))\n"
        "assert c.shape == (2, 3) and s.shape == (2, 3, 3)\n"
        "assert not [m for m in sys.modules if m.split('.')[0] in ('torch', 'gpytorch')]\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_chunks_of_problems_equal_fits_alone(rng, monkeypatch) -> None:
    """With chunks of 5 (as restart_batch_size gives for N = 300), the 2 x 3 problems are a batch
    of 5 and a plain model of 1; each output still equals its own fit_gp."""
    import flatgp_torch.gp.multi_output as multi_output

    monkeypatch.setattr(multi_output, "restart_batch_size", lambda num_data, problems: 5)
    train_x, train_y = data(rng)
    fit = fit_multi_output(
        train_x, train_y, num_inputs=M, iterations=5, restarts=3, seed=1, progress=False
    )
    assert len(fit.records) == 2
    for i in range(P):
        alone = ControlAffineGP(train_x, train_y[:, i], num_inputs=M)
        _, record = fit_gp(alone, iterations=5, restarts=3, seed=1, progress=False)
        np.testing.assert_allclose(fit.final_loss[i], record.final_loss, rtol=1e-9)
        assert fit.best[i] == record.best
        batched = dict(fit.models[i].named_parameters())
        for name, parameter in alone.named_parameters():
            np.testing.assert_allclose(
                batched[name].detach().numpy(), parameter.detach().numpy(), rtol=1e-8, atol=1e-10
            )


def _numpy_posterior(rng, z, u, profiles, shared_beta, prior_mean=None, noise=1e-2):
    """An exact AffinePosterior of random hyperparameters (numpy only) on ``(z, u)``."""
    from flatgp_torch.gp.np_kernels import StationaryKernel

    def kernel(profile):
        return StationaryKernel(
            profile, rng.uniform(0.5, 2.0, z.shape[1]), rng.uniform(0.5, 2), None
        )

    alpha = kernel(profiles[0])
    betas = [kernel(profiles[1])] if shared_beta else [kernel(p) for p in profiles[1:]]
    gram = alpha.gram(z, z)
    for j in range(u.shape[1]):
        gram += u[:, j, None] * betas[0 if shared_beta else j].gram(z, z) * u[None, :, j]
    gram += noise * np.eye(len(z))
    return AffinePosterior(
        train_inputs=np.column_stack([z, u]), weights=rng.normal(size=len(z)),
        cholesky_factor=np.linalg.cholesky(gram), alpha_kernel=alpha, beta_kernels=betas,
        num_inputs=u.shape[1], mean_constant=0.3, prior_mean=prior_mean,
    )  # fmt: skip


def test_one_query_of_all_outputs_at_once_equals_each_output(rng) -> None:
    """The stacked one-state query (one kernel evaluation and one batched product for all
    outputs; mixed profiles, shared and per-input beta kernels, a prior mean on one output)
    equals each output's own affine_form, which the tests above hold to gpytorch."""
    z, u = rng.uniform(-1, 1, (30, NUM_FLAT)), rng.normal(size=(30, M))
    outputs = [
        _numpy_posterior(rng, z, u, ("rbf", "matern52"), True, _numpy_prior_mean),
        _numpy_posterior(rng, z, u, ("matern32", "rbf", "matern12"), False),
    ]
    posterior = MultiOutputPosterior(outputs)
    assert posterior._stacked is not None  # the path under test
    for query in rng.uniform(-1.5, 1.5, (20, NUM_FLAT)):
        c, sigma = posterior.affine_form(query)
        for i, output in enumerate(outputs):
            c_i, sigma_i = output.affine_form(query)
            np.testing.assert_allclose(c[i], c_i, rtol=1e-12, atol=1e-13)
            np.testing.assert_allclose(sigma[i], sigma_i, rtol=1e-10, atol=1e-13)
        np.testing.assert_array_equal(sigma, np.swapaxes(sigma, -1, -2))
    uneven = MultiOutputPosterior(
        [outputs[0], _numpy_posterior(rng, z[:20], u[:20], ("rbf",) * 2, True)]
    )
    assert uneven._stacked is None  # different N: one query per output, same contract
    assert uneven.affine_form(z[0]).c.shape == (2, M + 1)
    with pytest.raises(ValueError, match="NaN or inf"):
        posterior.affine_form(np.full(NUM_FLAT, np.nan))


def test_stacked_query_of_singular_sigma_is_psd_and_equals_each_output(rng) -> None:
    """Every training state thrice (three inputs) and noise 1e-14: at those states each Sigma_i
    is zero to rounding, so some have no Cholesky factor and the stacked query projects them
    (the others it returns as they are). PSD, and equal to 1e-12 (the prior's scale is 0.5-2)
    to each output's own affine_form, which always projects."""
    states = rng.uniform(-1, 1, (10, NUM_FLAT))
    z, u = np.repeat(states, 3, axis=0), rng.normal(size=(30, M))
    outputs = [
        _numpy_posterior(rng, z, u, ("rbf", "rbf"), True, noise=1e-14),
        _numpy_posterior(rng, z, u, ("matern52", "rbf", "rbf"), False, noise=1e-14),
    ]
    posterior = MultiOutputPosterior(outputs)
    assert posterior._stacked is not None
    for query in np.concatenate([states, states + 1e-3]):
        _, sigma = posterior.affine_form(query)
        for i, output in enumerate(outputs):
            np.testing.assert_allclose(sigma[i], output.affine_form(query).Sigma, atol=1e-12)
            assert np.linalg.eigvalsh(sigma[i])[0] >= -1e-15
