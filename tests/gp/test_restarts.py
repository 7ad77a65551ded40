"""Restart initialisations and the restart batching rule."""

from __future__ import annotations

import numpy as np
import torch
from gpytorch.constraints import Interval

from flatgp_torch.gp.model import ControlAffineGP
from flatgp_torch.gp.restarts import restart_batch, restart_batch_size, restart_initialisations
from tests.helpers.gp_models import control_affine_data


def test_restart_batch_size_rule() -> None:
    assert restart_batch_size(250, 8) == 8
    assert restart_batch_size(500, 8) == 2
    assert restart_batch_size(513, 8) == 1
    assert restart_batch_size(1000, 8) == 1
    assert restart_batch_size(100, 3) == 3


def test_perturbations_stay_within_a_factor_of_ten_of_the_lower_bound_gap() -> None:
    x, y = control_affine_data(30, seed=1)
    model = ControlAffineGP(x, y)
    base = model.covar_module.alpha_kernel.base_kernel
    base.register_constraint("raw_lengthscale", Interval(1e-3, 4.0))
    base.lengthscale = torch.tensor([[1.0, 3.9]], dtype=torch.float64)
    initialisations = restart_initialisations(model, 50, seed=2)
    constraints = {name: c for name, _, c in model.named_parameters_and_constraints()}
    for name, parameter in model.named_parameters():
        np.testing.assert_array_equal(initialisations[0][name], parameter.detach())
        constraint = constraints[name]
        lower = constraint.lower_bound.item()
        gap = constraint.transform(parameter.detach()) - lower
        for restart in initialisations[1:]:
            ratio = (constraint.transform(restart[name]) - lower) / gap
            upper = constraint.upper_bound.item()
            capped = lower + ratio * gap >= upper - 1e-3 * (upper - lower) - 1e-12
            assert ((ratio >= 0.1 - 1e-9) & ((ratio <= 10 + 1e-9) | capped)).all(), name
    values = torch.stack(
        [
            base.raw_lengthscale_constraint.transform(
                r["covar_module.alpha_kernel.base_kernel.raw_lengthscale"]
            )
            for r in initialisations
        ]
    )
    assert (values < 4.0).all() and values.max() > 3.99 - 1e-9
    repeated = restart_initialisations(model, 50, seed=2)
    for first, second in zip(initialisations, repeated, strict=True):
        for name in first:
            np.testing.assert_array_equal(first[name], second[name])


def test_a_batch_of_restarts_stacks_parameters_and_training_data() -> None:
    x, y = control_affine_data(20, seed=3)
    model = ControlAffineGP(x, y)
    initialisations = restart_initialisations(model, 3, seed=4)
    batch = restart_batch(model, initialisations)
    assert batch.train_inputs[0].shape == (3, 20, 3) and batch.train_targets.shape == (3, 20)
    for name, parameter in batch.named_parameters():
        for i in range(3):
            np.testing.assert_array_equal(parameter[i].detach(), initialisations[i][name])
    single = restart_batch(model, initialisations[1:2])
    assert single.train_inputs[0].shape == (20, 3)


def test_perturbed_outputscales_stay_below_an_upper_bound() -> None:
    x, y = control_affine_data(30, seed=3)
    model = ControlAffineGP(x, y)
    beta = model.covar_module.beta_kernel_for(0)
    beta.register_constraint("raw_outputscale", Interval(1e-6, 2.0))
    beta.outputscale = torch.tensor(1.5, dtype=torch.float64)
    name = "covar_module.beta_kernels.0.raw_outputscale"
    values = torch.stack(
        [
            beta.raw_outputscale_constraint.transform(init[name])
            for init in restart_initialisations(model, 50, seed=4)
        ]
    )
    assert torch.isfinite(values).all() and (values < 2.0).all() and values.max() > 1.99
