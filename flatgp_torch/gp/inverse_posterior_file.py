r"""The second posterior-file kind: the inverse GP of the robust LQR of [5] (numpy only).

The float64 :data:`INVERSE_ARRAYS` (inputs laid out :math:`[z, v]`, target
:math:`\hat\psi(z, u) - v`) are the keyword arguments of
:class:`~flatgp_torch.gp.inverse_posterior.InversePosterior`; the header
(:class:`InverseHeader`, schema ``flatgp_torch.inverse_posterior``) and the SHA-256 checksum are
those of :mod:`~flatgp_torch.gp.posterior_file`. Loading never unpickles.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from flatgp_torch._version import __version__
from flatgp_torch.gp.posterior_file import (
    SCHEMA_VERSION,
    PosteriorFileError,
    read_payload,
    write_checked,
)
from flatgp_torch.schema import at_least, build

__all__ = [
    "INVERSE_ARRAYS",
    "INVERSE_SCHEMA_NAME",
    "InverseHeader",
    "read_inverse_posterior_file",
    "write_inverse_posterior_file",
]

FloatArray = NDArray[np.float64]

INVERSE_SCHEMA_NAME = "flatgp_torch.inverse_posterior"
#: The tensors of an inverse-GP file, in the argument order of ``InversePosterior``.
INVERSE_ARRAYS = (
    "train_inputs",
    "weights",
    "cholesky",
    "lengthscale",
    "outputscale",
    "mean_constant",
    "noise_variance",
)


@dataclass(frozen=True)
class InverseHeader:
    """The JSON header of an inverse-GP file; ``user``: provenance (system, targets, seed)."""

    schema: str
    schema_version: int
    library_version: str
    state_dim: int = field(metadata=at_least(1))
    num_train: int = field(metadata=at_least(1))
    user: Mapping[str, Any]
    kind: Literal["inverse_gp"] = "inverse_gp"
    kernel: Literal["rbf_ard"] = "rbf_ard"
    input_layout: tuple[str, str] = ("z", "v")
    target: Literal["psi_hat(z, u) - v"] = "psi_hat(z, u) - v"
    sha256: str = ""


def _inverse_shapes(n: int, num_train: int) -> dict[str, tuple[int, ...]]:
    sizes = {"train_inputs": (num_train, n + 1), "cholesky": (num_train, num_train)}
    return {**sizes, "weights": (num_train,), "lengthscale": (n + 1,)} | dict.fromkeys(
        INVERSE_ARRAYS[4:], ()
    )


def write_inverse_posterior_file(
    path: str | os.PathLike[str],
    arrays: Mapping[str, Any],
    metadata: Mapping[str, Any] | None = None,
) -> Path:
    """Write the :data:`INVERSE_ARRAYS` of an inverse GP atomically; return the path."""
    tensors = {name: np.array(arrays[name], dtype=np.float64, order="C") for name in INVERSE_ARRAYS}
    num_train, width = tensors["train_inputs"].shape
    header = InverseHeader(
        schema=INVERSE_SCHEMA_NAME,
        schema_version=SCHEMA_VERSION,
        library_version=__version__,
        state_dim=width - 1,
        num_train=num_train,
        user=dict(metadata or {}),
    )
    return write_checked(path, header, tensors)


def read_inverse_posterior_file(
    path: str | os.PathLike[str],
) -> tuple[dict[str, FloatArray], InverseHeader]:
    """The checked :data:`INVERSE_ARRAYS` (keyword arguments of ``InversePosterior``) and the
    header of a file of :func:`write_inverse_posterior_file` (numpy only).

    :raises PosteriorFileError: naming the file, as :func:`read_posterior_file`.
    """
    file = Path(path)
    raw, tensors = read_payload(file, INVERSE_SCHEMA_NAME)
    try:
        header = build(InverseHeader, raw, "header")
        expected = _inverse_shapes(header.state_dim, header.num_train)
        if set(tensors) != set(expected):
            raise ValueError(f"tensors {sorted(tensors)}, expected {sorted(expected)}")
        for name, shape in expected.items():
            tensor = tensors[name]
            if tensor.shape != shape or tensor.dtype != np.float64:
                raise ValueError(f"tensor {name!r} must be float64 of shape {shape}")
            if not np.all(np.isfinite(tensor)):
                raise ValueError(f"tensor {name!r} must be finite")
    except (KeyError, TypeError, ValueError) as error:
        raise PosteriorFileError(f"{file}: {error}") from None
    return {name: tensors[name] for name in INVERSE_ARRAYS}, header
