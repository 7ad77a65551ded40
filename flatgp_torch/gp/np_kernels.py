r"""Numpy implementations of the stationary base kernels that an exported posterior supports.

Every supported block kernel of a :class:`~flatgp_torch.ControlAffineKernel` is

.. math::

    k(z, z') = s \, f(r), \qquad
    r^2 = \sum_{d \in D} \frac{(z_d - z'_d)^2}{\ell_d^2},

with output scale :math:`s` (1 without a ``ScaleKernel``), active dimensions :math:`D` of the
flat state :math:`z`, one lengthscale per active dimension (ARD) or one shared, and the profile

.. math::

    f_{\mathrm{RBF}}(r) = e^{-r^2/2}, \quad
    f_{1/2}(r) = e^{-r}, \quad
    f_{3/2}(r) = (1 + \sqrt{3} r) e^{-\sqrt{3} r}, \quad
    f_{5/2}(r) = \left(1 + \sqrt{5} r + \tfrac{5}{3} r^2\right) e^{-\sqrt{5} r},

exactly GPyTorch's ``RBFKernel`` and ``MaternKernel(nu)``. This module is numpy-only; the
conversion from GPyTorch modules lives in :mod:`flatgp_torch.gp.export`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

#: Profile name -> human readable kernel, in the order used by error messages.
SUPPORTED_PROFILES: dict[str, str] = {
    "rbf": "RBFKernel",
    "matern12": "MaternKernel(nu=0.5)",
    "matern32": "MaternKernel(nu=1.5)",
    "matern52": "MaternKernel(nu=2.5)",
}
SUPPORTED_KERNELS_TEXT = (
    ", ".join(SUPPORTED_PROFILES.values()) + ", each bare or inside ScaleKernel, ARD or not"
)

_SQRT3 = math.sqrt(3.0)
_SQRT5 = math.sqrt(5.0)


def profile_of_squared_distance(profile: str, r2: FloatArray) -> FloatArray:
    r"""Evaluate :math:`f` at :math:`r = \sqrt{r^2}` for an array of squared distances ``r2 >= 0``."""
    if profile == "rbf":
        return np.exp(-0.5 * r2)
    r = np.sqrt(r2)
    if profile == "matern12":
        return np.exp(-r)
    if profile == "matern32":
        sr = _SQRT3 * r
        return (1.0 + sr) * np.exp(-sr)
    if profile == "matern52":
        sr = _SQRT5 * r
        return (1.0 + sr + sr * sr / 3.0) * np.exp(-sr)
    raise ValueError(f"unknown kernel profile {profile!r}; supported: {SUPPORTED_KERNELS_TEXT}")


@dataclass(frozen=True)
class StationaryKernel:
    r"""One block kernel :math:`k(z, z') = s f(r)` (see the module docstring).

    Attributes:
        profile: one of :data:`SUPPORTED_PROFILES`.
        lengthscale: ``(d,)`` with ``d`` the number of active dimensions (ARD) or ``(1,)``.
        outputscale: :math:`s > 0`.
        active_dims: indices into ``z`` the kernel reads, or ``None`` for all of ``z``.

    Example:
        >>> k = StationaryKernel("rbf", np.array([2.0]), 1.5, None)
        >>> float(k.gram(np.zeros((1, 1)), np.array([[2.0]]))[0, 0])  # 1.5 * exp(-1/2)
        0.9097959895689501
    """

    profile: str
    lengthscale: FloatArray
    outputscale: float
    active_dims: tuple[int, ...] | None

    def __post_init__(self) -> None:
        if self.profile not in SUPPORTED_PROFILES:
            raise ValueError(
                f"unknown kernel profile {self.profile!r}; supported: {SUPPORTED_KERNELS_TEXT}"
            )
        lengthscale = np.asarray(self.lengthscale, dtype=np.float64)
        if lengthscale.ndim != 1 or lengthscale.size < 1 or not np.all(lengthscale > 0):
            raise ValueError(f"lengthscale must be a positive 1-D array, got {lengthscale!r}")
        if not (math.isfinite(self.outputscale) and self.outputscale > 0):
            raise ValueError(f"outputscale must be finite and > 0, got {self.outputscale!r}")
        object.__setattr__(self, "lengthscale", lengthscale)

    def check_state_dim(self, state_dim: int) -> None:
        """Raise ``ValueError`` unless this kernel can act on flat states of length ``state_dim``."""
        dims = list(range(state_dim)) if self.active_dims is None else list(self.active_dims)
        if len(set(dims)) != len(dims) or not all(0 <= d < state_dim for d in dims):
            raise ValueError(
                f"active_dims {dims} must be distinct columns of the {state_dim} flat states"
            )
        if self.lengthscale.size not in (1, len(dims)):
            raise ValueError(
                f"lengthscale has {self.lengthscale.size} entries for {len(dims)} active dims"
            )

    def inverse_lengthscales(self, state_dim: int) -> FloatArray:
        r"""``(n,)`` weights :math:`w` with :math:`r^2 = \lVert w \odot (z - z') \rVert^2`.

        :math:`w_d = 1/\ell_d` on the active dimensions and 0 elsewhere, so that kernels with
        different ``active_dims`` share one layout (and one vectorised distance computation).
        """
        self.check_state_dim(state_dim)
        weights = np.zeros(state_dim)
        dims = slice(None) if self.active_dims is None else list(self.active_dims)
        weights[dims] = 1.0 / self.lengthscale
        return weights

    def of_squared_distance(self, r2: FloatArray) -> FloatArray:
        r""":math:`s f(\sqrt{r^2})` for squared scaled distances ``r2``."""
        return self.outputscale * profile_of_squared_distance(self.profile, r2)

    def gram(self, z1: FloatArray, z2: FloatArray) -> FloatArray:
        r"""Cross-covariance :math:`k(z_{1,i}, z_{2,j})` of ``z1 (N1, n)`` and ``z2 (N2, n)``."""
        weights = self.inverse_lengthscales(z1.shape[-1])
        return self.of_squared_distance(squared_distances(z1 * weights, (z2 * weights).T))

    def to_spec(self, prefix: str) -> tuple[dict[str, Any], dict[str, FloatArray]]:
        """JSON description and tensors (named ``prefix + ".lengthscale"`` etc.) of this kernel."""
        spec = {
            "profile": self.profile,
            "active_dims": None if self.active_dims is None else list(self.active_dims),
            "lengthscale": f"{prefix}.lengthscale",
            "outputscale": f"{prefix}.outputscale",
        }
        tensors = {
            f"{prefix}.lengthscale": self.lengthscale,
            f"{prefix}.outputscale": np.array([self.outputscale]),
        }
        return spec, tensors

    @classmethod
    def from_spec(
        cls, spec: Mapping[str, Any], tensors: Mapping[str, FloatArray]
    ) -> StationaryKernel:
        """Inverse of :meth:`to_spec`; raises ``ValueError``/``KeyError`` on malformed input."""
        outputscale = np.asarray(tensors[spec["outputscale"]])
        if outputscale.shape != (1,):
            raise ValueError(f"{spec['outputscale']} must have shape (1,), got {outputscale.shape}")
        dims = spec["active_dims"]
        if dims is not None and not all(
            isinstance(d, int) and not isinstance(d, bool) for d in dims
        ):
            raise ValueError(f"active_dims must be a list of integers, got {dims!r}")
        return cls(
            profile=spec["profile"],
            lengthscale=np.asarray(tensors[spec["lengthscale"]], dtype=np.float64),
            outputscale=float(outputscale[0]),
            active_dims=None if dims is None else tuple(dims),
        )


def squared_distances(a: FloatArray, b_t: FloatArray) -> FloatArray:
    r"""Pairwise :math:`\lVert a_i - b_j \rVert^2` of ``a (..., B, d)`` and ``b_t (..., d, N)``.

    ``b`` is passed transposed so that the long axis ``N`` is contiguous. Computed from exact
    differences (no :math:`|a|^2 + |b|^2 - 2 a \cdot b` cancellation, always :math:`\ge 0`):
    for ``B == 1`` as one ``(..., d, N)`` difference, otherwise one coordinate at a time with
    ``(..., B, N)`` temporaries only. Returns ``(..., B, N)``.
    """
    if a.shape[-2] == 1:
        diff = b_t - a[..., 0, :, None]
        np.square(diff, out=diff)
        return diff.sum(axis=-2)[..., None, :]
    r2 = np.zeros((*np.broadcast_shapes(a.shape[:-2], b_t.shape[:-2]), a.shape[-2], b_t.shape[-1]))
    for d in range(a.shape[-1]):
        diff = a[..., :, d, None] - b_t[..., d, None, :]
        np.square(diff, out=diff)
        r2 += diff
    return r2
