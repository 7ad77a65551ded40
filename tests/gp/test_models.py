"""ControlAffineGP and fit_gp against an independent numpy/scipy marginal likelihood and known functions."""

from __future__ import annotations

import math

import gpytorch
import numpy as np
import pytest
import scipy.linalg
import torch
from gpytorch.constraints import GreaterThan, Interval, Positive
from gpytorch.kernels import RBFKernel, ScaleKernel

from flatgp_torch.gp.defaults import (
    LENGTHSCALE_LOWER_BOUND,
    NOISE_LOWER_BOUND,
    OUTPUTSCALE_LOWER_BOUND,
)
from flatgp_torch.gp.fit import FitRecord, fit_gp
from flatgp_torch.gp.means import AffineMean
from flatgp_torch.gp.model import ControlAffineGP
from flatgp_torch.gp.restarts import restart_batch_size

DTYPE = torch.float64


def control_affine_data(num_data: int, seed: int, noise_std: float = 0.05):
    r""":math:`v = \sin z_0 + 0.5 z_1 + (1 + 0.5 \cos z_0) u` + noise, z ~ N(0, I), u ~ U(-2, 2)."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(num_data, 2))
    u = rng.uniform(-2, 2, size=num_data)
    v = np.sin(z[:, 0]) + 0.5 * z[:, 1] + (1 + 0.5 * np.cos(z[:, 0])) * u
    v = v + noise_std * rng.normal(size=num_data)
    return torch.from_numpy(np.column_stack([z, u])), torch.from_numpy(v)


def numpy_rbf(
    z1: np.ndarray, z2: np.ndarray, lengthscale: np.ndarray, outputscale: float
) -> np.ndarray:
    d = (z1[:, None, :] - z2[None, :, :]) / lengthscale
    return outputscale * np.exp(-0.5 * np.sum(d**2, axis=-1))


def hyperparameters(model: ControlAffineGP) -> dict[str, np.ndarray]:
    alpha, beta = model.covar_module.alpha_kernel, model.covar_module.beta_kernel_for(0)
    return {
        "alpha_lengthscale": alpha.base_kernel.lengthscale.detach().numpy().reshape(-1),
        "alpha_outputscale": alpha.outputscale.item(),
        "beta_lengthscale": beta.base_kernel.lengthscale.detach().numpy().reshape(-1),
        "beta_outputscale": beta.outputscale.item(),
        "noise": model.likelihood.noise.item(),
    }


def numpy_negative_mll(x: np.ndarray, y: np.ndarray, h: dict[str, np.ndarray]) -> float:
    r"""Independent :math:`\frac{1}{2N}(y^\top K^{-1} y + \log\det K + N\log 2\pi)` (m = 1, zero mean)."""
    z, u = x[:, :-1], x[:, -1]
    k = numpy_rbf(z, z, h["alpha_lengthscale"], h["alpha_outputscale"])
    k += u[:, None] * numpy_rbf(z, z, h["beta_lengthscale"], h["beta_outputscale"]) * u[None, :]
    k += h["noise"] * np.eye(len(y))
    factor = scipy.linalg.cho_factor(k, lower=True)
    quadratic = y @ scipy.linalg.cho_solve(factor, y)
    logdet = 2 * np.sum(np.log(np.diag(factor[0])))
    return 0.5 * (quadratic + logdet + len(y) * math.log(2 * math.pi)) / len(y)


def test_default_initialisation_follows_the_data() -> None:
    x, y = control_affine_data(60, seed=0)
    model = ControlAffineGP(x, y)
    z, u = x[:, :2].numpy(), x[:, 2].numpy()
    second_moment = np.mean(y.numpy() ** 2)
    h = hyperparameters(model)
    np.testing.assert_allclose(h["alpha_lengthscale"], z.std(axis=0, ddof=1), rtol=1e-10)
    np.testing.assert_allclose(h["beta_lengthscale"], z.std(axis=0, ddof=1), rtol=1e-10)
    np.testing.assert_allclose(h["alpha_outputscale"], second_moment / 2, rtol=1e-10)
    np.testing.assert_allclose(
        h["beta_outputscale"], second_moment / (2 * np.mean(u**2)), rtol=1e-10
    )
    np.testing.assert_allclose(h["noise"], 1e-2 * second_moment, rtol=1e-8)
    assert float(model.likelihood.noise_covar.raw_noise_constraint.lower_bound) == pytest.approx(
        NOISE_LOWER_BOUND
    )
    for block in (model.covar_module.alpha_kernel, model.covar_module.beta_kernel_for(0)):
        # gpytorch stores constraint bounds in the default dtype (float32): compare to 1e-7
        outputscale_bound = float(block.raw_outputscale_constraint.lower_bound)
        assert outputscale_bound == pytest.approx(OUTPUTSCALE_LOWER_BOUND, rel=1e-7)
        lengthscale_bound = float(block.base_kernel.raw_lengthscale_constraint.lower_bound)
        assert lengthscale_bound == pytest.approx(LENGTHSCALE_LOWER_BOUND, rel=1e-7)
    assert isinstance(model.mean_module, gpytorch.means.ZeroMean)
    assert model.covar_module.num_inputs == 1 and model.covar_module.shared_beta
    assert model.train_inputs[0] is not None and torch.equal(model.train_inputs[0], x)


def test_initialisation_uses_the_residual_of_the_prior_mean_and_keeps_user_kernels() -> None:
    x, y = control_affine_data(40, seed=1)
    mean = AffineMean(lambda z: torch.sin(z[..., 0]), lambda z: 1.0 + 0 * z[..., 0])
    user_alpha = ScaleKernel(RBFKernel()).to(DTYPE)
    model = ControlAffineGP(x, y, mean_module=mean, alpha_kernel=user_alpha)
    residual = y.numpy() - np.sin(x[:, 0].numpy()) - x[:, 2].numpy()
    assert model.covar_module.alpha_kernel.outputscale.item() == pytest.approx(math.log(2))
    np.testing.assert_allclose(
        hyperparameters(model)["noise"], 1e-2 * np.mean(residual**2), rtol=1e-8
    )


def test_initialise_from_data_sets_user_blocks_and_rejects_unsupported_ones() -> None:
    rng = np.random.default_rng(21)
    x = torch.from_numpy(rng.normal(size=(50, 4)) * [1.0, 3.0, 0.5, 2.0])
    y = torch.from_numpy(rng.normal(size=50))
    alpha = ScaleKernel(gpytorch.kernels.MaternKernel(nu=2.5)).to(DTYPE)  # not ARD
    shared_beta = ScaleKernel(RBFKernel(ard_num_dims=2)).to(DTYPE)
    model = ControlAffineGP(x, y, num_inputs=2, alpha_kernel=alpha, beta_kernel=shared_beta)
    model.initialise_from_data()
    spread = x[:, :2].numpy().std(axis=0, ddof=1)
    second_moment = np.mean(y.numpy() ** 2)
    u_sq = np.mean(x[:, 2:].numpy() ** 2, axis=0).mean()
    assert alpha.base_kernel.lengthscale.item() == pytest.approx(spread.mean(), rel=1e-10)
    assert alpha.outputscale.item() == pytest.approx(second_moment / 2, rel=1e-10)
    np.testing.assert_allclose(shared_beta.base_kernel.lengthscale.detach().numpy()[0], spread)
    assert shared_beta.outputscale.item() == pytest.approx(second_moment / (4 * u_sq), rel=1e-10)
    plain = ControlAffineGP(x, y, num_inputs=2, alpha_kernel=RBFKernel().to(DTYPE))
    with pytest.raises(TypeError, match="alpha_kernel must be a ScaleKernel"):
        plain.initialise_from_data()
    plain.initialise_from_data(alpha=False)


def test_two_inputs_get_one_default_beta_block_each() -> None:
    rng = np.random.default_rng(2)
    x = torch.from_numpy(rng.normal(size=(30, 4)))
    y = torch.from_numpy(rng.normal(size=30))
    model = ControlAffineGP(x, y, num_inputs=2)
    assert len(model.covar_module.beta_kernels) == 2
    u_sq = np.mean(x[:, 2:].numpy() ** 2, axis=0)
    for j in range(2):
        outputscale = model.covar_module.beta_kernel_for(j).outputscale.item()
        assert outputscale == pytest.approx(np.mean(y.numpy() ** 2) / (4 * u_sq[j]), rel=1e-10)


def test_batched_model_equals_independent_models() -> None:
    xs, ys = zip(*(control_affine_data(25, seed=s) for s in (3, 4)), strict=True)
    batched = ControlAffineGP(torch.stack(xs), torch.stack(ys)).eval()
    x_test = torch.stack([control_affine_data(7, seed=s)[0] for s in (5, 6)])
    assert batched.batch_shape == torch.Size([2])
    with torch.no_grad():
        joint = batched(x_test)
        for i in range(2):
            single = ControlAffineGP(xs[i], ys[i]).eval()
            prediction = single(x_test[i])
            torch.testing.assert_close(joint.mean[i], prediction.mean)
            torch.testing.assert_close(joint.variance[i], prediction.variance)


def test_numpy_data_is_accepted() -> None:
    x, y = control_affine_data(10, seed=7)
    model = ControlAffineGP(x.numpy(), y.numpy())
    assert model.train_inputs[0].dtype == torch.float64


def test_bad_training_data_is_rejected_with_the_offending_row() -> None:
    x, y = control_affine_data(10, seed=8)
    x_nan = x.clone()
    x_nan[6, 1] = float("nan")
    with pytest.raises(ValueError, match=r"train_x contains NaN or inf in row \(6,\)"):
        ControlAffineGP(x_nan, y)
    y_inf = y.clone()
    y_inf[3] = float("inf")
    with pytest.raises(ValueError, match=r"train_y contains NaN or inf at row \(3,\)"):
        ControlAffineGP(x, y_inf)
    batched = torch.stack([x, x_nan])
    with pytest.raises(ValueError, match=r"row \(1, 6\)"):
        ControlAffineGP(batched, torch.stack([y, y]))
    with pytest.raises(ValueError, match=r"train_y must have shape \(10,\)"):
        ControlAffineGP(x, y[:9])
    with pytest.raises(ValueError, match="got 2 columns"):
        ControlAffineGP(x[:, :2], y, num_inputs=2)
    with pytest.raises(ValueError, match="shape"):
        ControlAffineGP(x[0], y[0])
    with pytest.raises(TypeError, match=r"train_x must be a torch\.Tensor"):
        ControlAffineGP(x.tolist(), y)
    with pytest.raises(TypeError, match="floating-point"):
        ControlAffineGP(x.long(), y)
    with pytest.raises(ValueError, match="num_inputs"):
        ControlAffineGP(x, y, num_inputs=0)


def test_fit_loss_is_the_exact_marginal_likelihood_above_800_points() -> None:
    x, y = control_affine_data(900, seed=9)
    model, record = fit_gp(ControlAffineGP(x, y), iterations=2, progress=False)
    assert isinstance(record, FitRecord)
    assert record.loss_history.shape == (1, 2) and record.final_loss.shape == (1,)
    expected = numpy_negative_mll(x.numpy(), y.numpy(), hyperparameters(model))
    assert record.final_loss[0] == pytest.approx(expected, rel=1e-10)
    assert record.best == 0 and record.batch_sizes == (1,) and record.jitter == 0.0
    assert not model.training


def test_fit_of_independent_batched_gps_sums_their_exact_losses() -> None:
    data = [control_affine_data(40, seed=s) for s in (19, 20)]
    x, y = torch.stack([d[0] for d in data]), torch.stack([d[1] for d in data])
    model, record = fit_gp(ControlAffineGP(x, y), iterations=3, progress=False)
    expected = 0.0
    for i in range(2):
        single = ControlAffineGP(data[i][0], data[i][1])
        batched_parameters = dict(model.named_parameters())
        for name, parameter in single.named_parameters():
            parameter.data = batched_parameters[name].detach()[i]
        expected += numpy_negative_mll(
            data[i][0].numpy(), data[i][1].numpy(), hyperparameters(single)
        )
    assert record.final_loss.shape == (1,)
    assert record.final_loss[0] == pytest.approx(expected, rel=1e-10)


def test_fit_recovers_a_known_control_affine_function() -> None:
    x, y = control_affine_data(150, seed=10)
    x_test, y_test = control_affine_data(200, seed=11, noise_std=0.0)
    model, record = fit_gp(ControlAffineGP(x, y), iterations=150, lr=0.05, progress=False)
    assert record.final_loss[0] < record.loss_history[0, 0] - 0.5
    with torch.no_grad():
        mean = model(x_test).mean
    rmse = torch.sqrt(torch.mean((mean - y_test) ** 2)).item()
    assert rmse < 0.1 * y_test.std().item()


def test_restarts_keep_the_lowest_final_loss_in_an_unbatched_model() -> None:
    x, y = control_affine_data(80, seed=12)
    model, record = fit_gp(ControlAffineGP(x, y), iterations=15, restarts=4, seed=3, progress=False)
    assert record.loss_history.shape == (4, 15) and record.final_loss.shape == (4,)
    assert record.best == int(np.argmin(record.final_loss))
    assert len(set(np.round(record.loss_history[:, 0], 6))) == 4  # differently initialised
    assert model.covar_module.batch_shape == torch.Size([])
    assert model.likelihood.noise.shape == (1,)
    expected = numpy_negative_mll(x.numpy(), y.numpy(), hyperparameters(model))
    assert record.final_loss[record.best] == pytest.approx(expected, rel=1e-10)


def test_batched_restarts_equal_sequential_fits_of_the_same_initialisation() -> None:
    x, y = control_affine_data(60, seed=13)
    options = {"iterations": 10, "restarts": 3, "seed": 5, "progress": False}
    batched_model, batched = fit_gp(ControlAffineGP(x, y), restart_chunk=3, **options)
    sequential_model, sequential = fit_gp(ControlAffineGP(x, y), restart_chunk=1, **options)
    assert batched.batch_sizes == (3,) and sequential.batch_sizes == (1, 1, 1)
    np.testing.assert_allclose(batched.loss_history, sequential.loss_history, rtol=1e-9)
    np.testing.assert_allclose(batched.final_loss, sequential.final_loss, rtol=1e-9)
    for (name, p), (_, q) in zip(
        batched_model.named_parameters(), sequential_model.named_parameters(), strict=True
    ):
        torch.testing.assert_close(p, q, rtol=1e-8, atol=1e-10, msg=name)
    _, single = fit_gp(ControlAffineGP(x, y), iterations=10, progress=False)
    np.testing.assert_allclose(batched.loss_history[0], single.loss_history[0], rtol=1e-9)


def test_lbfgs_fits_to_the_exact_marginal_likelihood() -> None:
    x, y = control_affine_data(80, seed=14)
    model, record = fit_gp(
        ControlAffineGP(x, y), iterations=15, lr=1.0, optimizer="lbfgs", progress=False
    )
    assert record.optimizer == "lbfgs"
    assert record.final_loss[0] < record.loss_history[0, 0] - 0.5
    expected = numpy_negative_mll(x.numpy(), y.numpy(), hyperparameters(model))
    assert record.final_loss[0] == pytest.approx(expected, rel=1e-10)


def test_singular_covariance_is_rescued_by_recorded_jitter() -> None:
    x = torch.zeros(10, 3, dtype=DTYPE)  # ten identical inputs: K is rank one without noise
    y = torch.ones(10, dtype=DTYPE)
    likelihood = gpytorch.likelihoods.GaussianLikelihood(noise_constraint=GreaterThan(0.0)).to(
        DTYPE
    )
    likelihood.noise = 1e-30
    _, record = fit_gp(ControlAffineGP(x, y, likelihood), iterations=1, lr=1e-6, progress=False)
    assert 1e-8 <= record.jitter <= 1e-4


def test_indefinite_covariance_raises_naming_n_and_jitter() -> None:
    x, y = control_affine_data(20, seed=15)
    negative = ScaleKernel(RBFKernel(), outputscale_constraint=Interval(-10.0, -1.0)).to(DTYPE)
    with pytest.raises(RuntimeError, match=r"N=20 points.*1e-08, 1e-07, 1e-06, 1e-05, 1e-04"):
        fit_gp(ControlAffineGP(x, y, alpha_kernel=negative), iterations=1, progress=False)


def test_restart_batch_size_rule() -> None:
    assert restart_batch_size(250, 8) == 8
    assert restart_batch_size(500, 8) == 2
    assert restart_batch_size(513, 8) == 1
    assert restart_batch_size(1000, 8) == 1
    assert restart_batch_size(100, 3) == 3


def test_progress_bar_is_shown_unless_disabled(capsys) -> None:
    x, y = control_affine_data(20, seed=16)
    fit_gp(ControlAffineGP(x, y), iterations=2, progress=True)
    assert "fit_gp" in capsys.readouterr().err
    fit_gp(ControlAffineGP(x, y), iterations=2, progress=False)
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"iterations": 0}, "iterations must be an int >= 1"),
        ({"restarts": 0}, "restarts must be an int >= 1"),
        ({"lr": -1.0}, "lr must be a positive"),
        ({"optimizer": "sgd"}, "optimizer must be 'adam' or 'lbfgs'"),
        ({"restart_chunk": 0}, "restart_chunk must be an int >= 1"),
        ({"max_cholesky_size": 0}, "max_cholesky_size"),
    ],
)
def test_fit_gp_rejects_bad_arguments(kwargs, message) -> None:
    x, y = control_affine_data(10, seed=17)
    with pytest.raises(ValueError, match=message):
        fit_gp(ControlAffineGP(x, y), progress=False, **kwargs)


def test_restarts_of_a_batched_model_are_rejected() -> None:
    x, y = control_affine_data(10, seed=18)
    model = ControlAffineGP(torch.stack([x, x]), torch.stack([y, y]))
    with pytest.raises(ValueError, match="restarts > 1 needs a non-batched model"):
        fit_gp(model, restarts=2, progress=False)
    with pytest.raises(TypeError, match="ExactGP"):
        fit_gp(torch.nn.Linear(2, 1), progress=False)


def test_initialise_from_data_tightens_positive_constraints_and_keeps_stricter_ones() -> None:
    x, y = control_affine_data(30, seed=22)
    alpha = ScaleKernel(RBFKernel(ard_num_dims=2)).to(DTYPE)  # gpytorch's Positive() constraints
    strict = RBFKernel(ard_num_dims=2, lengthscale_constraint=GreaterThan(5.0))
    beta = ScaleKernel(strict, outputscale_constraint=Interval(0.0, 1e3)).to(DTYPE)
    model = ControlAffineGP(x, y, alpha_kernel=alpha, beta_kernel=beta)
    assert isinstance(alpha.raw_outputscale_constraint, Positive)  # user blocks left as given
    model.initialise_from_data()
    outputscale_bound = float(alpha.raw_outputscale_constraint.lower_bound)
    assert outputscale_bound == pytest.approx(OUTPUTSCALE_LOWER_BOUND, rel=1e-7)
    lengthscale_bound = float(alpha.base_kernel.raw_lengthscale_constraint.lower_bound)
    assert lengthscale_bound == pytest.approx(LENGTHSCALE_LOWER_BOUND, rel=1e-7)
    assert float(strict.raw_lengthscale_constraint.lower_bound) == 5.0
    assert isinstance(beta.raw_outputscale_constraint, Interval)
    assert float(beta.raw_outputscale_constraint.upper_bound) == 1e3
    # the data spread (~1) is below the stricter bound: the lengthscale starts at twice it
    np.testing.assert_allclose(strict.lengthscale.detach().numpy(), [[10.0, 10.0]], rtol=1e-12)
    np.testing.assert_allclose(
        alpha.base_kernel.lengthscale.detach().numpy()[0], x[:, :2].numpy().std(axis=0, ddof=1)
    )


def test_a_vanishing_outputscale_stays_at_its_bound_and_exports(tmp_path) -> None:
    from flatgp_torch.gp.export import export_posterior
    from flatgp_torch.gp.posterior import load_posterior

    x, y = control_affine_data(40, seed=23)
    y = y - (1 + 0.5 * torch.cos(x[:, 0])) * x[:, 2]  # no input dependence: beta -> 0 is optimal
    model = ControlAffineGP(x, y)
    model.covar_module.beta_kernel_for(0).raw_outputscale.data.fill_(-800.0)  # softplus -> 0
    beta_outputscale = model.covar_module.beta_kernel_for(0).outputscale.item()
    assert beta_outputscale == pytest.approx(OUTPUTSCALE_LOWER_BOUND, rel=1e-7)
    model, _ = fit_gp(model, iterations=20, lr=1.0, optimizer="lbfgs", progress=False)
    assert model.covar_module.beta_kernel_for(0).outputscale.item() > 0.0
    posterior = load_posterior(export_posterior(model, tmp_path / "posterior.safetensors"))
    with torch.no_grad():
        expected = model(x[:5]).mean.numpy()
    np.testing.assert_allclose(posterior.predict(x[:5, :2].numpy(), x[:5, 2].numpy())[0], expected)


class CliffMean(gpytorch.means.Mean):
    """Constant prior mean :math:`c`, undefined (NaN) for :math:`c > 1`."""

    def __init__(self, constant: float) -> None:
        super().__init__()
        self.register_parameter("constant", torch.nn.Parameter(torch.tensor(constant, dtype=DTYPE)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        cliff = torch.where(self.constant > 1, torch.nan, 0.0)
        return (self.constant + cliff).unsqueeze(-1).expand(x.shape[:-1])


@pytest.mark.parametrize(("optimizer", "lr"), [("lbfgs", 1.0), ("adam", 0.3)])
def test_a_non_finite_evaluation_stops_the_fit_at_the_last_finite_point(optimizer, lr) -> None:
    x, y = control_affine_data(40, seed=24)
    y = y + 3.0  # the likelihood wants c ~ 3, beyond the cliff at 1
    model = ControlAffineGP(x, y, mean_module=CliffMean(0.0))
    model, record = fit_gp(model, iterations=40, lr=lr, optimizer=optimizer, progress=False)
    constant = model.mean_module.constant.item()
    assert 0.0 < constant <= 1.0
    assert all(torch.isfinite(p).all() for p in model.parameters())
    (steps,) = record.steps
    assert 0 < steps < 40
    expected = numpy_negative_mll(x.numpy(), y.numpy() - constant, hyperparameters(model))
    assert record.final_loss[0] == pytest.approx(expected, rel=1e-10)
    np.testing.assert_array_equal(record.loss_history[0, steps:], record.final_loss[0])
    if optimizer == "lbfgs":  # the strong-Wolfe line search only accepts decreasing losses
        assert np.all(np.diff(record.loss_history[0, : steps + 1]) <= 1e-12)


def test_a_non_finite_batched_restart_stops_its_chunk_and_keeps_the_best() -> None:
    x, y = control_affine_data(40, seed=25)
    model = ControlAffineGP(x, y + 3.0, mean_module=CliffMean(0.0))
    model, record = fit_gp(
        model, iterations=40, lr=1.0, optimizer="lbfgs", restarts=2, restart_chunk=2, progress=False
    )
    assert record.batch_sizes == (2,) and record.steps[0] == record.steps[1] < 40
    assert np.isfinite(record.final_loss).all()
    assert model.mean_module.constant.item() <= 1.0


def test_a_non_finite_initial_point_raises() -> None:
    x, y = control_affine_data(20, seed=26)
    model = ControlAffineGP(x, y, mean_module=CliffMean(0.0))
    model.mean_module.constant.data.fill_(2.0)
    with pytest.raises(RuntimeError, match="not finite at the initial hyperparameters"):
        fit_gp(model, iterations=5, progress=False)
