"""fit_gp against an independent numpy/scipy marginal likelihood and known functions."""

from __future__ import annotations

import gpytorch
import numpy as np
import pytest
import torch
from gpytorch.constraints import GreaterThan, Interval
from gpytorch.kernels import RBFKernel, ScaleKernel

from flatgp_torch.gp.defaults import (
    OUTPUTSCALE_LOWER_BOUND,
)
from flatgp_torch.gp.fit import FitRecord, fit_gp
from flatgp_torch.gp.model import ControlAffineGP
from tests.helpers.gp_models import (
    control_affine_data,
    hyperparameters,
    numpy_negative_mll,
)

DTYPE = torch.float64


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


def test_a_non_finite_batched_restart_stops_on_its_own_and_keeps_the_best() -> None:
    x, y = control_affine_data(40, seed=25)
    options = {"iterations": 40, "lr": 1.0, "optimizer": "lbfgs", "restarts": 2, "progress": False}
    model, record = fit_gp(
        ControlAffineGP(x, y + 3.0, mean_module=CliffMean(0.0)), restart_chunk=2, **options
    )
    _, separate = fit_gp(
        ControlAffineGP(x, y + 3.0, mean_module=CliffMean(0.0)), restart_chunk=1, **options
    )
    assert record.batch_sizes == (2,) and record.steps == separate.steps
    assert np.isfinite(record.final_loss).all()
    np.testing.assert_allclose(record.final_loss, separate.final_loss, rtol=1e-9)
    assert model.mean_module.constant.item() <= 1.0


@pytest.mark.parametrize("kind", ["forward", "inverse"])
def test_lbfgs_restarts_batched_equal_their_separate_fits(kind) -> None:
    """The pipeline's fits (4 restarts, L-BFGS to the tolerance): every restart of the batch
    ends where its own unbatched fit ends, to the optimiser's tolerance."""
    from flatgp_torch.gp.inverse_model import InverseGP

    x, y = control_affine_data(60, seed=27)
    build = (
        (lambda: ControlAffineGP(x, y)) if kind == "forward" else (lambda: InverseGP(x, y).double())
    )
    options = {"iterations": 200, "lr": 1.0, "optimizer": "lbfgs", "restarts": 4, "seed": 2}
    batched_model, batched = fit_gp(build(), restart_chunk=4, progress=False, **options)
    separate_model, separate = fit_gp(build(), restart_chunk=1, progress=False, **options)
    assert batched.batch_sizes == (4,) and separate.batch_sizes == (1, 1, 1, 1)
    assert max(batched.steps) < 200  # every restart converged
    np.testing.assert_allclose(batched.final_loss, separate.final_loss, rtol=1e-8, atol=1e-10)
    assert batched.steps == separate.steps
    best = batched.final_loss[batched.best]
    assert separate.final_loss[separate.best] == pytest.approx(best, rel=1e-10)
    separate_values = dict(separate_model.named_parameters())
    for name, raw, constraint in batched_model.named_parameters_and_constraints():
        other = separate_values[name]
        if constraint is not None:
            raw, other = constraint.transform(raw), constraint.transform(other)
        torch.testing.assert_close(raw, other, rtol=1e-5, atol=1e-8, msg=name)


def test_a_non_finite_initial_point_raises() -> None:
    x, y = control_affine_data(20, seed=26)
    model = ControlAffineGP(x, y, mean_module=CliffMean(0.0))
    model.mean_module.constant.data.fill_(2.0)
    with pytest.raises(RuntimeError, match="not finite at the initial hyperparameters"):
        fit_gp(model, iterations=5, progress=False)


def test_the_size_limits_of_fit_and_export_are_the_one_shared_default() -> None:
    import inspect

    from flatgp_torch.gp.defaults import MAX_CHOLESKY_SIZE
    from flatgp_torch.gp.export import export_posterior

    for function in (fit_gp, export_posterior):
        default = inspect.signature(function).parameters["max_cholesky_size"].default
        assert default is MAX_CHOLESKY_SIZE, function.__name__


def test_a_max_outputscale_bounds_the_fitted_beta_outputscale() -> None:
    r"""``max_outputscale`` of the config's beta block (an ``Interval`` constraint): the fitted
    :math:`\sigma_\beta^2` of every restart stays below it, read from the trained model, where
    the same data unbounded fit a larger one."""
    from flatgp_torch.config import KernelConfig
    from flatgp_torch.pipelines.gp_fits import block_kernel

    x, y = control_affine_data(60, seed=24)
    bound = 0.1

    def fitted_beta_outputscale(spec: KernelConfig) -> float:
        model = ControlAffineGP(x, y, beta_kernel=block_kernel(spec, 2))
        model.initialise_from_data()
        model, record = fit_gp(model, iterations=50, lr=1.0, optimizer="lbfgs", restarts=3,
                               progress=False)  # fmt: skip
        assert np.isfinite(record.final_loss).all()
        return model.covar_module.beta_kernel_for(0).outputscale.item()

    assert fitted_beta_outputscale(KernelConfig()) > 2 * bound
    bounded = fitted_beta_outputscale(KernelConfig(max_outputscale=bound))
    # gpytorch stores constraint bounds in the default dtype (float32): compare to 1e-7
    assert OUTPUTSCALE_LOWER_BOUND < bounded <= bound * (1 + 1e-7)
    assert bounded == pytest.approx(bound, rel=1e-2)  # the bound binds


@pytest.mark.parametrize(
    ("kind", "negative_log_density"),
    [
        ("half_normal", lambda v, s: v / (2 * s**2) + np.log(s * np.sqrt(np.pi / 2))),
        ("half_cauchy", lambda v, s: np.log1p(v / s**2) + np.log(np.pi * s / 2)),
    ],
)
def test_an_outputscale_prior_adds_its_negative_log_density_of_the_std_to_the_loss(
    kind: str, negative_log_density
) -> None:
    r"""``outputscale_prior`` of the config's beta block: the fit's loss is the negative log
    marginal likelihood plus :math:`-\log p(\sigma_\beta) / N` at :math:`\sigma_\beta =
    \sqrt{\sigma^2_\beta}` (the density of :class:`~flatgp_torch.config.OutputscalePriorConfig`),
    so the best restart is chosen by the MAP-II objective; a tight prior shrinks the fitted
    outputscale, which keeps its softplus (``Positive``) constraint."""
    from flatgp_torch.config import KernelConfig, OutputscalePriorConfig
    from flatgp_torch.pipelines.gp_fits import block_kernel

    x, y = control_affine_data(60, seed=24)
    scale = 0.1

    def fitted(spec: KernelConfig) -> tuple[ControlAffineGP, FitRecord]:
        model = ControlAffineGP(x, y, beta_kernel=block_kernel(spec, 2))
        model.initialise_from_data()
        return fit_gp(model, iterations=50, lr=1.0, optimizer="lbfgs", restarts=3, progress=False)

    free, _ = fitted(KernelConfig())
    spec = KernelConfig(outputscale_prior=OutputscalePriorConfig(scale, kind))
    model, record = fitted(spec)
    beta = model.covar_module.beta_kernel_for(0)
    assert type(beta.raw_outputscale_constraint) is GreaterThan
    variance = beta.outputscale.item()
    assert variance < 0.7 * free.covar_module.beta_kernel_for(0).outputscale.item()
    expected = numpy_negative_mll(x.numpy(), y.numpy(), hyperparameters(model))
    expected += negative_log_density(variance, scale) / len(y)
    assert record.final_loss[record.best] == pytest.approx(expected, rel=1e-9)
    assert record.best == int(np.argmin(record.final_loss))
