r"""Validation of the training data of a control-affine GP: ``train_x (..., N, n + m)``, ``train_y (..., N)``."""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["validated_training_data"]


def _as_float_tensor(value: torch.Tensor | np.ndarray, name: str) -> torch.Tensor:
    if isinstance(value, np.ndarray):
        value = torch.from_numpy(value)
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor or numpy array, got {type(value).__name__}")
    if not value.is_floating_point():
        raise TypeError(f"{name} must have a floating-point dtype, got {value.dtype}")
    return value


def _first_bad_row(bad: torch.Tensor) -> tuple[int, ...]:
    return tuple(int(i) for i in bad.nonzero()[0])


def validated_training_data(
    train_x: torch.Tensor | np.ndarray, train_y: torch.Tensor | np.ndarray, num_inputs: int
) -> tuple[torch.Tensor, torch.Tensor]:
    r"""``(train_x, train_y)`` as float tensors of one dtype, after checking shapes and finiteness.

    ``train_x`` holds the flat state :math:`z` (``n >= 1`` columns) then :math:`u`
    (``num_inputs`` columns); ``train_y`` has the shape of ``train_x`` without its last axis.
    Errors name the first row holding a NaN or inf.
    """
    if isinstance(num_inputs, bool) or not isinstance(num_inputs, int) or num_inputs < 1:
        raise ValueError(f"num_inputs must be a positive int, got {num_inputs!r}")
    train_x = _as_float_tensor(train_x, "train_x")
    train_y = _as_float_tensor(train_y, "train_y").to(train_x.dtype)
    if train_x.dim() < 2:
        raise ValueError(f"train_x must have shape (..., N, n + m), got {tuple(train_x.shape)}")
    if train_x.size(-1) <= num_inputs:
        raise ValueError(
            f"train_x needs n + m columns with n >= 1 and m = num_inputs = {num_inputs}, "
            f"got {train_x.size(-1)} columns"
        )
    if train_x.size(-2) == 0:
        raise ValueError("train_x has no rows (N = 0)")
    if train_y.shape != train_x.shape[:-1]:
        raise ValueError(
            f"train_y must have shape {tuple(train_x.shape[:-1])} (train_x without its last axis), "
            f"got {tuple(train_y.shape)}"
        )
    bad_x = ~torch.isfinite(train_x).all(dim=-1)
    if bad_x.any():
        raise ValueError(f"train_x contains NaN or inf in row {_first_bad_row(bad_x)}")
    bad_y = ~torch.isfinite(train_y)
    if bad_y.any():
        raise ValueError(f"train_y contains NaN or inf at row {_first_bad_row(bad_y)}")
    return train_x, train_y
