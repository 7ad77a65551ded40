r"""The numpy runtime of the posterior of :math:`p` flat outputs, one control-affine GP each.

Output :math:`i` of a system with flat input :math:`v = (v_1, \dots, v_p) = \alpha(z) + \beta(z) u`
is learned by its own GP, :math:`v_i = \psi_i(z, u) + \eta_i`, with its own hyperparameters; the
GPs are independent, so at a flat state :math:`z` the posterior of :math:`v` is

.. math::

    \mathbb E[\psi_i(z, u)] = c_i^\top \bar u, \qquad
    \operatorname{Cov}[\psi_i(z, u), \psi_k(z, u)] = \delta_{ik}\, \bar u^\top \Sigma_i \bar u,
    \qquad \bar u = [1, u],

with :math:`(c_i, \Sigma_i)` the affine form of output :math:`i`
(:class:`~flatgp_torch.gp.posterior.AffinePosterior`). :meth:`MultiOutputPosterior.affine_form`
stacks them: ``c (..., p, m + 1)`` and ``Sigma (..., p, m + 1, m + 1)``, the contract of
DESIGN §5 that the multi-input filter reads. One query of exact posteriors with the same number
of training points (at most :data:`~flatgp_torch.gp.posterior.DENSE_PRODUCT_MAX_N`) is one
computation for all outputs (:class:`_StackedQuery`): the kernel vectors of every block of
every output at once, :math:`W_i = L_i^{-1} [k_{i,0}, \dots, k_{i,m}]` as one triangular
matrix-vector product (BLAS ``dtrmv``) per kernel vector, in place, and one batched Gram matrix
:math:`W_i^\top W_i`. ``dtrmv`` reads only the triangle of :math:`L_i^{-1}` and packs nothing:
for ``m + 1 = 3`` vectors (one thread, CPU time) it took 29 / 78 / 156 us at ``N = 250 / 400 /
512`` where the dense ``(3, N) @ (N, N)`` product (which BLAS packs, zero triangle included)
took 51 / 131 / 259 us and one ``dtrmm`` 42 / 95 / 211 us (at ``N = 100``: 8.9 against 7.6
and 7.2 us). The projection of :math:`\Sigma_i` onto the PSD cone
(:func:`~flatgp_torch._psd.project_psd`, an eigendecomposition) is skipped when every
:math:`\Sigma_i` has a Cholesky factor (LAPACK ``dpotrf``; for ``p = 2``, ``m = 2`` the two
calls took 6 us of CPU time where the projection took 21):
positive definite to working precision, so the projection would change it by at most a
rounding of :math:`\lVert \Sigma_i \rVert` (it clips eigenvalues below 0 only).
:func:`load_posterior` loads a file of one output (returning today's
:class:`~flatgp_torch.gp.posterior.AffinePosterior`, shapes unchanged) or of several
(:mod:`~flatgp_torch.gp.multi_output_file`). numpy, scipy and safetensors only.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.lapack import dpotrf

from flatgp_torch._psd import project_psd
from flatgp_torch.control.affine_form import AffineForm
from flatgp_torch.gp.multi_output_file import read_multi_output_file
from flatgp_torch.gp.np_kernels import profile_of_squared_distance
from flatgp_torch.gp.posterior import (
    DENSE_PRODUCT_MAX_N,
    AffinePosterior,
    PriorMean,
    QueryParts,
    posterior_from_contents,
)
from flatgp_torch.gp.posterior_file import PosteriorFileError, decode_posterior, read_payload
from flatgp_torch.gp.variance_factor import lower_triangular_rows

__all__ = ["MultiOutputPosterior", "load_posterior"]

FloatArray = NDArray[np.float64]


class _StackedQuery:
    r"""One query of several exact posteriors of the same ``N`` as one computation (module docstring).

    The blocks of all outputs are stacked (``(sum_i K_i, n, N)`` scaled training inputs), so the
    kernel vectors are a few numpy operations whatever ``p``; the :math:`L_i^{-1}` are the
    outputs' own (Fortran-ordered, not copied). It gives each output's
    :meth:`~flatgp_torch.gp.posterior.AffinePosterior.affine_form` to rounding.
    """

    def __init__(self, parts: Sequence[QueryParts]) -> None:
        offsets = np.cumsum([0] + [len(part.block_profiles) for part in parts])
        profiles = [name for part in parts for name in part.block_profiles]
        self._p, self._width = len(parts), len(parts[0].mean_offset)
        self._inverse_lengthscales = np.concatenate([part.inverse_lengthscales for part in parts])
        self._scaled_train = np.concatenate([part.scaled_train for part in parts])
        self._profile_blocks = [
            (name, [k for k, other in enumerate(profiles) if other == name])
            for name in sorted(set(profiles))
        ]
        self._row_block = np.concatenate(
            [part.row_block + offset for part, offset in zip(parts, offsets, strict=False)]
        )
        self._row_weight = np.concatenate([part.row_weight for part in parts])
        self._inverse_factors = [np.asfortranarray(part.inverse_factor) for part in parts]
        self._weights = np.stack([part.weights for part in parts])[:, :, None]
        self._mean_offset = np.stack([part.mean_offset for part in parts])
        self._prior_covariance = np.stack([part.prior_covariance for part in parts])
        self._prior_means = [
            (i, part.prior_mean_of_floats)
            for i, part in enumerate(parts)
            if part.prior_mean_of_floats is not None
        ]

    def affine_form(self, z: FloatArray) -> AffineForm:
        """``c (p, m + 1)`` and ``Sigma (p, m + 1, m + 1)`` at one finite ``z (n,)``."""
        diff = self._scaled_train - (self._inverse_lengthscales * z)[:, :, None]
        np.square(diff, out=diff)
        r2 = diff.sum(axis=1)  # (blocks, N)
        if len(self._profile_blocks) == 1:
            profiles = profile_of_squared_distance(self._profile_blocks[0][0], r2)
        else:
            for name, blocks in self._profile_blocks:
                r2[blocks] = profile_of_squared_distance(name, r2[blocks])
            profiles = r2
        rows = profiles[self._row_block]
        rows *= self._row_weight
        rows = rows.reshape(self._p, self._width, -1)
        c = np.matmul(rows, self._weights)[:, :, 0]
        c += self._mean_offset
        for inverse_factor, output_rows in zip(self._inverse_factors, rows, strict=True):
            lower_triangular_rows(inverse_factor, output_rows)  # in place: rows <- L^{-1} rows
        if self._prior_means:
            components = z.tolist()
            for i, prior_mean in self._prior_means:
                alpha_hat, beta_hat = prior_mean(components)
                c[i, 0] += alpha_hat
                c[i, 1:] += beta_hat
        sigma = self._prior_covariance - np.matmul(rows, rows.transpose(0, 2, 1))
        sigma += sigma.transpose(0, 2, 1)
        sigma *= 0.5  # exactly symmetric, as the SYRK of one output's query
        if not all(dpotrf(output_sigma, clean=0)[1] == 0 for output_sigma in sigma):
            project_psd(sigma)  # in place; skipped when every Cholesky exists (module docstring)
        return AffineForm(c, sigma)


class MultiOutputPosterior:
    r"""The independent posteriors of :math:`p` flat outputs, queried together.

    :param outputs: one posterior per flat output (any objects with ``affine_form`` and
        ``predict``, of the same ``state_dim`` and ``num_inputs``).
    :param metadata: the file's metadata, exposed as :attr:`metadata`.
    """

    def __init__(
        self, outputs: Sequence[AffinePosterior], metadata: Mapping[str, Any] | None = None
    ) -> None:
        if len(outputs) < 1:
            raise ValueError("a multi-output posterior needs at least one output")
        shapes = {(output.state_dim, output.num_inputs) for output in outputs}
        if len(shapes) != 1:
            raise ValueError(f"the outputs differ in (state_dim, num_inputs): {sorted(shapes)}")
        self.outputs = tuple(outputs)
        self._metadata = dict(metadata or {})
        parts = [getattr(output, "query_parts", lambda: None)() for output in self.outputs]
        sizes = {part.weights.shape[0] for part in parts if part is not None}
        stackable = None not in parts and len(sizes) == 1 and max(sizes) <= DENSE_PRODUCT_MAX_N
        self._stacked = _StackedQuery(parts) if stackable else None  # type: ignore[arg-type]

    @property
    def state_dim(self) -> int:
        """``n``, the length of the flat state ``z`` (all outputs' chains)."""
        return self.outputs[0].state_dim

    @property
    def num_inputs(self) -> int:
        """``m``."""
        return self.outputs[0].num_inputs

    @property
    def num_outputs(self) -> int:
        """``p``."""
        return len(self.outputs)

    @property
    def metadata(self) -> dict[str, Any]:
        """The file's JSON header (schema, sections, user metadata, ...)."""
        return self._metadata

    def affine_form(self, z: ArrayLike) -> AffineForm:
        r"""``c (..., p, m + 1)`` and ``Sigma (..., p, m + 1, m + 1)`` at ``z`` (``(n,)``, ``(B, n)``).

        Output :math:`i` has mean :math:`c_i^\top \bar u` and variance
        :math:`\bar u^\top \Sigma_i \bar u`.
        """
        if self._stacked is not None:
            query = np.asarray(z, dtype=np.float64)
            if query.shape == (self.state_dim,) and all(map(math.isfinite, query.tolist())):
                return self._stacked.affine_form(query)
        forms = [output.affine_form(z) for output in self.outputs]
        return AffineForm(
            np.stack([form.c for form in forms], axis=-2),
            np.stack([form.Sigma for form in forms], axis=-3),
        )

    def predict(self, z: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        r"""Latent mean and variance of every output, shape ``(..., p)`` each.

        :param z: ``(n,)`` or ``(B, n)``. :param u: ``(m,)`` or ``(B, m)`` (as
            :meth:`~flatgp_torch.gp.posterior.AffinePosterior.predict`).
        """
        predictions = [output.predict(z, u) for output in self.outputs]
        return (
            np.stack([mean for mean, _ in predictions], axis=-1),
            np.stack([var for _, var in predictions], axis=-1),
        )


def load_posterior(
    path: str | os.PathLike[str],
    *,
    prior_mean: PriorMean | Sequence[PriorMean | None] | None = None,
) -> AffinePosterior | MultiOutputPosterior:
    r"""Load a posterior file of one flat output or of several (numpy only; never unpickles).

    :param path: a file written by :func:`~flatgp_torch.gp.export.export_posterior`.
    :param prior_mean: as for :func:`flatgp_torch.gp.posterior.load_posterior`; for several
        outputs, one entry (or ``None``) per output.
    :returns: an :class:`~flatgp_torch.gp.posterior.AffinePosterior` for a file of one output
        (exactly what :func:`flatgp_torch.gp.posterior.load_posterior` returns), else a
        :class:`MultiOutputPosterior`.
    :raises ValueError: naming the file, as :func:`flatgp_torch.gp.posterior.load_posterior`.
    """
    payload = read_payload(path)
    header, tensors = payload
    if header.get("num_outputs", 1) == 1:
        try:
            contents = decode_posterior(header, tensors)
        except (KeyError, TypeError, ValueError) as error:
            raise PosteriorFileError(f"{Path(path)}: {error}") from None
        return posterior_from_contents(contents, header, path, prior_mean)  # type: ignore[arg-type]
    sections, header = read_multi_output_file(path, payload)
    means = [None] * len(sections) if prior_mean is None else list(prior_mean)  # type: ignore
    if len(means) != len(sections):
        raise ValueError(
            f"{Path(path)}: prior_mean has {len(means)} entries for {len(sections)} outputs"
        )
    outputs = [
        posterior_from_contents(section, header, path, mean)
        for section, mean in zip(sections, means, strict=True)
    ]
    return MultiOutputPosterior(outputs, metadata=header)
