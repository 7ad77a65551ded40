"""The checks of the training data, with the offending row named."""

from __future__ import annotations

import pytest
import torch

from flatgp_torch.gp.model import ControlAffineGP
from tests.helpers.gp_models import (
    control_affine_data,
)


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
