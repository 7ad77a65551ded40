"""SparseControlAffineGP and its ELBO fit, against gpytorch's own VariationalELBO and predictions."""

from __future__ import annotations

import gpytorch
import numpy as np
import pytest
import torch

from flatgp_torch.gp.fit import fit_gp
from flatgp_torch.gp.model import ControlAffineGP
from flatgp_torch.gp.objectives import ElboObjective
from flatgp_torch.gp.sparse_model import SparseControlAffineGP
from tests.helpers.gp_models import control_affine_data

DTYPE = torch.float64


def test_inducing_points_start_at_evenly_spaced_rows_and_q_at_the_prior() -> None:
    x, y = control_affine_data(100, seed=0)
    model = SparseControlAffineGP(x, y, num_inducing=5)
    rows = [0, 25, 50, 74, 99]
    np.testing.assert_array_equal(model.variational_strategy.inducing_points.detach(), x[rows])
    q = model.variational_strategy.variational_distribution
    np.testing.assert_array_equal(q.mean.detach(), np.zeros(5))
    np.testing.assert_array_equal(q.covariance_matrix.detach(), np.eye(5))
    assert SparseControlAffineGP(x[:3], y[:3], num_inducing=10).num_inducing == 3
    exact = ControlAffineGP(x, y)  # the same data-driven initialisation
    for (name, a), (_, b) in zip(
        exact.covar_module.named_parameters(), model.covar_module.named_parameters(), strict=True
    ):
        np.testing.assert_array_equal(a.detach(), b.detach(), err_msg=name)


def _randomised(model: SparseControlAffineGP, seed: int) -> SparseControlAffineGP:
    generator = torch.Generator().manual_seed(seed)
    distribution = model.variational_strategy._variational_distribution
    size = distribution.variational_mean.numel()
    with torch.no_grad():
        distribution.variational_mean.copy_(torch.randn(size, generator=generator, dtype=DTYPE))
        factor = torch.eye(size, dtype=DTYPE) + 0.2 * torch.randn(
            size, size, generator=generator, dtype=DTYPE
        ).tril(-1)
        distribution.chol_variational_covar.copy_(factor)
    return model


def test_full_data_elbo_equals_gpytorch_and_minibatches_average_to_it() -> None:
    x, y = control_affine_data(120, seed=1)
    model = _randomised(SparseControlAffineGP(x, y, num_inducing=16), seed=2)
    model.train()
    reference = gpytorch.mlls.VariationalELBO(model.likelihood, model, num_data=120)
    objective = ElboObjective(120, batch_size=30, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        full = objective.full_loss(model)
        np.testing.assert_allclose(full, -reference(model(x), y), rtol=1e-12)
        estimates = []
        for rows in torch.randperm(120, generator=torch.Generator().manual_seed(3)).split(30):
            objective.rows = rows
            estimates.append(objective.step_loss(model))
    np.testing.assert_allclose(torch.stack(estimates).mean(), full, rtol=1e-12)


def test_fit_on_minibatches_learns_the_function_and_keeps_the_record_contract() -> None:
    x, y = control_affine_data(800, seed=4)
    model = SparseControlAffineGP(x, y, num_inducing=32)
    fitted, record = fit_gp(model, iterations=150, lr=0.03, batch_size=128, progress=False)
    assert fitted is model and not model.training
    assert record.loss_history.shape == (1, 150) and record.final_loss.shape == (1,)
    assert record.final_loss[0] < record.loss_history[0, 0] - 1.0
    x_test, y_test = control_affine_data(300, seed=5)
    with torch.no_grad():
        prediction = model(x_test)
    rmse = torch.sqrt(torch.mean((prediction.mean - y_test) ** 2))
    assert rmse < 0.1 * y_test.std()


def test_sparse_restarts_run_one_by_one_and_keep_the_best() -> None:
    x, y = control_affine_data(200, seed=6)
    options = {"iterations": 30, "lr": 0.05, "batch_size": 64, "progress": False}
    model, record = fit_gp(SparseControlAffineGP(x, y, num_inducing=8), restarts=3, **options)
    assert record.batch_sizes == (1, 1, 1)
    assert record.best == int(np.argmin(record.final_loss))
    model.train()
    with torch.no_grad():
        loss = ElboObjective(200, None, torch.Generator()).full_loss(model)
    np.testing.assert_allclose(loss[0], record.final_loss[record.best], rtol=1e-10)
    _, repeated = fit_gp(SparseControlAffineGP(x, y, num_inducing=8), restarts=3, **options)
    np.testing.assert_array_equal(repeated.loss_history, record.loss_history)


@pytest.mark.parametrize(
    ("sparse", "kwargs", "message"),
    [
        (False, {"batch_size": 10}, "batch_size .* applies to a SparseControlAffineGP"),
        (True, {"batch_size": 0}, "batch_size must be an int >= 1"),
        (True, {"restarts": 2, "restart_chunk": 2}, "restart_chunk > 1 needs an ExactGP"),
    ],
)
def test_fit_gp_rejects_options_of_the_other_model_kind(sparse, kwargs, message) -> None:
    x, y = control_affine_data(20, seed=7)
    model = SparseControlAffineGP(x, y, num_inducing=4) if sparse else ControlAffineGP(x, y)
    with pytest.raises(ValueError, match=message):
        fit_gp(model, progress=False, **kwargs)


def test_bad_constructor_arguments_raise_clear_errors() -> None:
    x, y = control_affine_data(20, seed=8)
    with pytest.raises(ValueError, match="num_inducing must be a positive int"):
        SparseControlAffineGP(x, y, num_inducing=0)
    with pytest.raises(ValueError, match=r"takes train_x of shape \(N, n \+ m\)"):
        SparseControlAffineGP(torch.stack([x, x]), torch.stack([y, y]))
    with pytest.raises(ValueError, match="train_y contains NaN"):
        SparseControlAffineGP(x, torch.full_like(y, float("nan")))
