r"""Exported posterior of a control-affine GP and its numpy-only runtime.

For the kernel :math:`k = k_\alpha(z, z') + \sum_j u_j k_{\beta_j}(z, z') u'_j` (eq. 10), a
Gaussian likelihood with noise :math:`\sigma^2` and a prior mean affine in :math:`u`,
:math:`m(z, u) = \hat\alpha(z) + \hat\beta(z)^\top u`, the latent posterior of :math:`\psi(z, u)`
at a query :math:`z` is affine in :math:`u` in the mean and quadratic in the variance
(eqs. 11-12). With training inputs :math:`(z_i, u_i)_{i=1}^N`, the Cholesky factor
:math:`L L^\top = K + \sigma^2 I` and :math:`a = (K + \sigma^2 I)^{-1} (y - m(X))`, stack the
:math:`m + 1` kernel vectors

.. math::

    k_0(z) = [k_\alpha(z, z_i)]_i, \qquad k_j(z) = [k_{\beta_j}(z, z_i)\, u_{ij}]_i, \qquad
    W = L^{-1} [k_0, \dots, k_m] \in \mathbb{R}^{N \times (m+1)} .

Then, with :math:`\bar u = [1, u]`,

.. math::

    \mu(z, u) = c^\top \bar u, \quad c = [\hat\alpha(z), \hat\beta(z)] + [k_0, \dots, k_m]^\top a,
    \qquad
    \sigma^2(z, u) = \bar u^\top \Sigma \bar u, \quad
    \Sigma = \operatorname{diag}\big(k_\alpha(z, z), k_{\beta_1}(z, z), \dots\big) - W^\top W .

:math:`\Sigma` is the posterior covariance of :math:`(\alpha(z), \beta(z))`, hence PSD; the
runtime projects it onto the PSD cone (:func:`flatgp_torch._psd.project_psd`, the
Frobenius-nearest PSD matrix), which removes the round-off that could make it indefinite.
For :math:`m = 1` the paper's coefficients are :math:`\gamma = (c_0, c_1, \Sigma_{00}, 2\Sigma_{01}, \Sigma_{11})`.

A sparse GP (:mod:`~flatgp_torch.gp.sparse_arrays`) has this form with the inducing points as
training inputs, :math:`L L^\top = K_{ZZ} + \epsilon I`, :math:`a = L^{-\top}\mu`, :math:`S = R R^\top`
and :math:`\Sigma = \operatorname{diag}(\dots) + \epsilon e_0 e_0^\top + [k_0, \dots, k_m]^\top Q
[k_0, \dots, k_m]`, :math:`Q = L^{-\top}(S - I)L^{-1}`. Both kinds evaluate the correction through
one factor, :math:`Q = H_+^\top H_+ - H_-^\top H_-` (:mod:`~flatgp_torch.gp.variance_factor`:
the exact posterior's :math:`H_- = L^{-1}`), so :math:`\Sigma` is the prior block minus
:math:`V_-^\top V_- - V_+^\top V_+`, :math:`V_\pm = H_\pm [k_0, \dots, k_m]`: one product per query.

The file format is :mod:`flatgp_torch.gp.posterior_file`, the export from gpytorch
:mod:`flatgp_torch.gp.export`; loading and querying need numpy, scipy and safetensors only.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.blas import dtrmm

from flatgp_torch._array import SCALAR_MATH
from flatgp_torch._psd import project_psd, project_psd_2x2
from flatgp_torch.control.affine_form import AffineForm
from flatgp_torch.gp.np_kernels import (
    StationaryKernel,
    profile_of_squared_distance,
    squared_distances,
)
from flatgp_torch.gp.posterior_file import PosteriorFile, read_posterior_file
from flatgp_torch.gp.prior_mean import (
    PriorMean,
    check_prior_mean,
    resolve_prior_mean,
    single_query_prior_mean,
)
from flatgp_torch.gp.variance_factor import (
    exact_variance_factor,
    lower_triangular_rows,
    sparse_variance_factor,
)

__all__ = [
    "AffinePosterior",
    "PriorMean",
    "QueryParts",
    "load_posterior",
    "posterior_from_contents",
]

FloatArray = NDArray[np.float64]

#: Up to this many training points the factor fits in cache and a dense matmul beats TRMM (for
#: the triangular factor of an exact posterior).
DENSE_PRODUCT_MAX_N = 512
#: Bytes of each (m + 1) x B x N temporary of a batched query: chunks of queries small enough
#: for the element-wise kernel work to stay in cache (measured: 2 MiB beats 32 MiB by ~1.5x).
_BATCH_CHUNK_BYTES = 2 * 2**20
#: ...but at least this many queries per chunk, so that TRMM stays BLAS-3 efficient at large N.
_BATCH_CHUNK_MIN_ROWS = 128


class QueryParts(NamedTuple):
    r"""What a query of an exact :class:`AffinePosterior` reads, for queries of several posteriors at once.

    ``K`` block kernels (:math:`k_\alpha`, then the :math:`k_\beta`), ``N`` training points:
    ``inverse_lengthscales (K, n)``, ``scaled_train (K, n, N)``, ``block_profiles`` (``K`` names),
    ``row_block (m + 1,)`` and ``row_weight (m + 1, N)`` (kernel vector :math:`r` is the profile
    of block ``row_block[r]`` times ``row_weight[r]``), ``inverse_factor (N, N)`` :math:`L^{-1}`,
    ``weights (N,)``, ``mean_offset (m + 1,)``, ``prior_covariance (m + 1, m + 1)`` and the
    one-query prior mean (or ``None``).
    """

    inverse_lengthscales: FloatArray
    scaled_train: FloatArray
    block_profiles: tuple[str, ...]
    row_block: NDArray[np.intp]
    row_weight: FloatArray
    inverse_factor: FloatArray
    weights: FloatArray
    mean_offset: FloatArray
    prior_covariance: FloatArray
    prior_mean_of_floats: Any


class AffinePosterior:
    r"""Latent GP posterior :math:`\psi(z, u) \mid \mathcal{D}` in the affine form of eqs. 11-12.

    Usually obtained from :func:`load_posterior`. Everything that does not depend on the query
    is precomputed here: the variance factor :math:`H` (:math:`L^{-1}` of an exact posterior;
    Fortran order, for one BLAS product per query), the scaled training inputs of each block
    kernel and the training inputs :math:`u_{ij}`.

    :param train_inputs: ``(N, n + m)`` training inputs :math:`[z_i, u_i]`.
    :param weights: ``(N,)`` :math:`a = (K + \sigma^2 I)^{-1} (y - m(X))`.
    :param cholesky_factor: ``(N, N)`` lower-triangular :math:`L`, :math:`L L^\top = K + \sigma^2 I`.
    :param alpha_kernel: :math:`k_\alpha`.
    :param beta_kernels: one :math:`k_\beta` shared by all inputs, or one per input.
    :param num_inputs: ``m``, the trailing columns of ``train_inputs`` that are ``u``.
    :param mean_constant: constant added to :math:`c_0` (a folded ``ConstantMean``).
    :param prior_mean: affine prior mean ``fn(z (B, n)) -> (alpha (B,), beta (B, m))`` or None.
    :param metadata: the file's metadata, exposed as :attr:`metadata`.
    :param variational_factor: a sparse posterior's ``(M, M)`` :math:`R` (the module docstring),
        with ``train_inputs`` the inducing points and ``weights`` :math:`w`; None for an exact one.
    :param variance_jitter: :math:`\epsilon` of a sparse posterior, added to :math:`\Sigma_{00}`.

    Example (``m == 1``; ``z`` of the flat order the model was trained on)::

        posterior = load_posterior("run/posterior.safetensors")
        c, sigma = posterior.affine_form(z)           # (2,), (2, 2)
        g1, g2, g3, g4, g5 = posterior.gammas(z)      # mean g1 + g2 u, var g3 + g4 u + g5 u^2
        mean, var = posterior.predict(z_batch, u)     # (B,), (B,)
    """

    def __init__(
        self,
        *,
        train_inputs: FloatArray,
        weights: FloatArray,
        cholesky_factor: FloatArray,
        alpha_kernel: StationaryKernel,
        beta_kernels: Sequence[StationaryKernel],
        num_inputs: int,
        mean_constant: float = 0.0,
        prior_mean: PriorMean | None = None,
        metadata: Mapping[str, Any] | None = None,
        variational_factor: FloatArray | None = None,
        variance_jitter: float = 0.0,
    ) -> None:
        num_train, width = train_inputs.shape
        if weights.shape != (num_train,) or cholesky_factor.shape != (num_train, num_train):
            raise ValueError(
                f"weights {weights.shape} and cholesky_factor {cholesky_factor.shape} do not fit "
                f"{num_train} training inputs"
            )
        if not 1 <= num_inputs < width or len(beta_kernels) not in (1, num_inputs):
            raise ValueError(
                f"{len(beta_kernels)} beta kernels do not fit num_inputs={num_inputs} "
                f"with {width} input columns"
            )
        self._n = width - num_inputs
        self._m = num_inputs
        self._metadata = dict(metadata or {})
        blocks = [alpha_kernel, *beta_kernels]
        outputscales = np.array([block.outputscale for block in blocks])
        # Kernel vector r (k_0 = k_alpha, k_j = k_beta_j * u_j) is the profile of block
        # _row_block[r] times _row_weight[r] = outputscale * (1 or the training inputs u_j).
        self._row_block = np.array(
            [0] + [1 if len(beta_kernels) == 1 else 1 + j for j in range(num_inputs)]
        )
        u_train = train_inputs[:, self._n :].T
        self._row_weight = outputscales[self._row_block, None] * np.vstack(
            [np.ones(num_train), u_train]
        )
        self._prior_covariance = np.diag(outputscales[self._row_block])
        self._prior_covariance[0, 0] += variance_jitter
        self._sparse = variational_factor is not None
        self._variance = (
            exact_variance_factor(cholesky_factor)
            if variational_factor is None
            else sparse_variance_factor(cholesky_factor, variational_factor)
        )
        self._inverse_lengthscales = np.stack([b.inverse_lengthscales(self._n) for b in blocks])
        z_train = train_inputs[:, None, : self._n] * self._inverse_lengthscales  # (N, K, n)
        self._scaled_train = np.ascontiguousarray(z_train.transpose(1, 2, 0))  # (K, n, N)
        profiles = sorted({block.profile for block in blocks})
        # (profile, blocks using it); slice(None) when all blocks share one profile (no copies).
        self._profile_blocks = [
            (
                profile,
                slice(None)
                if len(profiles) == 1
                else [k for k, b in enumerate(blocks) if b.profile == profile],
            )
            for profile in profiles
        ]
        self._rows_are_blocks = self._row_block.tolist() == list(range(len(blocks)))
        self._block_profiles = tuple(block.profile for block in blocks)
        self._weights = np.ascontiguousarray(weights, dtype=np.float64)
        self._mean_offset = np.zeros(num_inputs + 1)
        self._mean_offset[0] = mean_constant
        self._mean_constant = float(mean_constant)
        self._prior_variances = np.diag(self._prior_covariance).tolist()
        self._prior_mean = prior_mean
        self._prior_mean_of_floats = (
            None if prior_mean is None else single_query_prior_mean(prior_mean, num_inputs)
        )

    @property
    def state_dim(self) -> int:
        """``n``, the length of the flat state ``z``."""
        return self._n

    @property
    def num_inputs(self) -> int:
        """``m``, the number of inputs ``u``."""
        return self._m

    @property
    def num_train(self) -> int:
        """``N``, the number of training points (of inducing points, for a sparse posterior)."""
        return self._weights.shape[0]

    @property
    def metadata(self) -> dict[str, Any]:
        """The file's JSON metadata (schema, kernel spec, mean spec, user metadata, ...)."""
        return self._metadata

    def query_parts(self) -> QueryParts | None:
        """The :class:`QueryParts` of an exact posterior; ``None`` for a sparse one."""
        if self._sparse:
            return None
        return QueryParts(
            self._inverse_lengthscales, self._scaled_train, self._block_profiles,
            self._row_block, self._row_weight, self._variance.matrix, self._weights,
            self._mean_offset, self._prior_covariance, self._prior_mean_of_floats,
        )  # fmt: skip

    def affine_form(self, z: ArrayLike) -> AffineForm:
        r"""The :class:`~flatgp_torch.control.affine_form.AffineForm` ``(c, Sigma)`` at ``z``.

        :math:`\mu(z, u) = c_0 + c_{1:}^\top u` and :math:`\sigma^2(z, u) = [1, u] \Sigma [1, u]^\top`.

        :param z: ``(n,)`` or ``(B, n)``.
        :returns: ``c`` of shape ``(..., m + 1)`` and symmetric PSD ``Sigma`` ``(..., m + 1, m + 1)``.
        """
        queries = self._as_queries(z)
        if queries.ndim == 1:
            return AffineForm._make(self._affine_form_one(queries, queries.tolist()))
        rows = self._chunk_rows()
        parts = [
            self._affine_form_rows(queries[start : start + rows])
            for start in range(0, queries.shape[0], rows)
        ]
        c, sigma = zip(*parts, strict=True)
        return AffineForm(np.concatenate(c), np.concatenate(sigma))

    def _chunk_rows(self) -> int:
        """Queries per chunk of a batch: its ``(m + 1, B, N)`` temporaries of about
        ``_BATCH_CHUNK_BYTES``."""
        return max(
            _BATCH_CHUNK_MIN_ROWS, _BATCH_CHUNK_BYTES // (8 * (self._m + 1) * self.num_train)
        )

    def gammas(self, z: ArrayLike) -> FloatArray:
        r"""The paper's :math:`(\gamma_1, \dots, \gamma_5) = (c_0, c_1, \Sigma_{00}, 2\Sigma_{01}, \Sigma_{11})`.

        Only for ``m == 1``. :param z: ``(n,)`` or ``(B, n)``. :returns: ``(..., 5)``.
        """
        if self._m != 1:
            raise ValueError(
                f"gammas are defined for num_inputs == 1, this posterior has {self._m}"
            )
        c, sigma = self.affine_form(z)
        return np.stack(
            [c[..., 0], c[..., 1], sigma[..., 0, 0], 2.0 * sigma[..., 0, 1], sigma[..., 1, 1]],
            axis=-1,
        )

    def predict(self, z: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        r"""Latent (noise-free) posterior mean and variance of :math:`\psi(z, u)`.

        :param z: ``(n,)`` or ``(B, n)``.
        :param u: ``(m,)`` or ``(B, m)``, broadcast against ``z``; for ``m == 1`` also a scalar
            or ``(B,)``.
        :returns: ``mean`` and ``var`` of the broadcast batch shape (``()`` for one query).
        """
        u_arr = np.asarray(u, dtype=np.float64)
        if self._m == 1 and (u_arr.ndim == 0 or (u_arr.ndim == 1 and u_arr.shape != (1,))):
            u_arr = u_arr[..., None]
        if u_arr.ndim == 0 or u_arr.shape[-1] != self._m:
            raise ValueError(
                f"u must have a trailing axis of length m={self._m}, got shape {np.shape(u)}"
            )
        u_bar = np.concatenate([np.ones((*u_arr.shape[:-1], 1)), u_arr], axis=-1)
        queries = self._as_queries(z)
        one_per_query = u_bar.ndim == 1 or (u_bar.ndim == 2 and u_bar.shape[0] in (1, len(queries)))
        if queries.ndim == 2 and one_per_query:  # one input per query: the direct products
            u_rows = np.broadcast_to(u_bar, (queries.shape[0], self._m + 1))
            step = self._chunk_rows()
            parts = [
                self._predict_rows(queries[start : start + step], u_rows[start : start + step])
                for start in range(0, queries.shape[0], step)
            ]
            mean, var = (np.concatenate(part) for part in zip(*parts, strict=True))
        else:  # e.g. many inputs at one state: the affine form, broadcast
            c, sigma = self.affine_form(queries)
            mean = np.einsum("...i,...i->...", c, u_bar)
            var = np.einsum("...i,...ij,...j->...", u_bar, sigma, u_bar)
        return mean, np.maximum(var, 0.0)

    def _predict_rows(
        self, queries: FloatArray, u_bar: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        r"""Mean and (unclipped) variance at ``queries (B, n)`` and ``u_bar = [1, u] (B, m + 1)``.

        The variance is linear in the kernel vectors, so it needs one factor product of the
        combined vector :math:`k = \sum_i \bar u_i k_i` per query instead of :math:`m + 1`:

        .. math::

            \sigma^2 = \bar u^\top \Sigma_{prior} \bar u - \lVert V_- k \rVert^2
            + \lVert V_+ k \rVert^2 \quad (\text{exact: } V_- = L^{-1},\ V_+ = 0),

        the quadratic form of :meth:`affine_form`'s :math:`\Sigma` before its PSD projection.
        """
        batch, width = queries.shape[0], self._m + 1
        rows = self._kernel_vectors(queries)  # (m + 1, B, N)
        c = self._mean_coefficients(rows.reshape(width * batch, self.num_train), queries)
        mean = np.einsum("bi,bi->b", c, u_bar)
        combined = rows[0] * u_bar[:, :1]
        for i in range(1, width):
            combined += rows[i] * u_bar[:, i : i + 1]
        w = self._factor_product(combined)
        split = self._variance.num_negative
        explained = np.einsum("bn,bn->b", w[:, :split], w[:, :split])
        if split < self.num_train:
            explained -= np.einsum("bn,bn->b", w[:, split:], w[:, split:])
        prior = np.einsum("bi,ij,bj->b", u_bar, self._prior_covariance, u_bar)
        return mean, prior - explained

    def _as_queries(self, z: ArrayLike) -> FloatArray:
        queries = np.asarray(z, dtype=np.float64)
        if queries.ndim not in (1, 2) or queries.shape[-1] != self._n:
            raise ValueError(
                f"z must have shape (n,) or (B, n) with n={self._n}, got {queries.shape}"
            )
        # one query: math.isfinite on its floats is ~8x cheaper than np.isfinite(...).all()
        if not (
            all(map(math.isfinite, queries.tolist()))
            if queries.ndim == 1
            else np.isfinite(queries).all()
        ):
            raise ValueError("z contains NaN or inf")
        return queries

    def _kernel_vectors(self, queries: FloatArray) -> FloatArray:
        r"""``(m + 1, B, N)`` kernel vectors :math:`k_0, \dots, k_m` of ``queries (B, n)``."""
        scaled = queries * self._inverse_lengthscales[:, None, :]  # (K, B, n)
        r2 = squared_distances(scaled, self._scaled_train)  # (K, B, N)
        if len(self._profile_blocks) == 1:
            profiles = profile_of_squared_distance(self._profile_blocks[0][0], r2)  # a new array
        else:
            for profile, blocks in self._profile_blocks:
                r2[blocks] = profile_of_squared_distance(profile, r2[blocks])  # f(r) in place
            profiles = r2
        rows = profiles if self._rows_are_blocks else profiles[self._row_block]
        rows *= self._row_weight[:, None, :]
        return rows

    def _factor_product(self, rows: FloatArray) -> FloatArray:
        r""":math:`(H k)^\top` of C-ordered ``rows (R, N)``, one BLAS product, C-ordered ``(R, N)``."""
        factor = self._variance.matrix
        if self.num_train <= DENSE_PRODUCT_MAX_N or not self._variance.triangular:
            return rows @ factor.T  # H is Fortran-ordered: its .T is C-ordered
        return dtrmm(1.0, factor, rows.T, lower=1).T

    def _factor_product_one(self, rows: FloatArray) -> FloatArray:
        r""":meth:`_factor_product` of one query's ``rows (m + 1, N)``, which it overwrites for a
        triangular factor (the exact posterior's :math:`L^{-1}`:
        :func:`~flatgp_torch.gp.variance_factor.lower_triangular_rows`)."""
        if not self._variance.triangular:
            return self._factor_product(rows)
        return lower_triangular_rows(self._variance.matrix, rows)

    def _mean_coefficients(self, rows: FloatArray, queries: FloatArray) -> FloatArray:
        """``c (B, m + 1)`` from the kernel vectors ``rows ((m + 1) B, N)`` of ``queries (B, n)``."""
        c = (rows @ self._weights).reshape(self._m + 1, queries.shape[0]).T
        c += self._mean_offset
        if self._prior_mean is not None:
            alpha_hat, beta_hat = self._prior_mean(queries)
            c[:, 0] += alpha_hat
            c[:, 1:] += beta_hat
        return c

    def _affine_form_one(
        self, query: FloatArray, components: list[float]
    ) -> tuple[FloatArray, FloatArray]:
        r"""``(c (m+1,), Sigma (m+1, m+1))`` at one ``query (n,)`` (``components``: its floats): the
        per-step path, :meth:`_affine_form_rows` without the batch axis, the small results as Python
        floats."""
        rows = self._kernel_vectors(query[None])[:, 0]  # (m + 1, N)
        c = (rows @ self._weights).tolist()
        w = self._factor_product_one(rows)
        c[0] += self._mean_constant
        if self._prior_mean_of_floats is not None:
            alpha_hat, beta_hat = self._prior_mean_of_floats(components)
            c[0] += alpha_hat
            for j, beta_j in enumerate(beta_hat, start=1):
                c[j] += beta_j
        gram = self._reduction(w)
        if self._m == 1:
            (g00, g01), (_, g11) = gram.tolist()
            v0, v1 = self._prior_variances
            p00, p01, p11 = project_psd_2x2(v0 - g00, -g01, v1 - g11, SCALAR_MATH)
            return np.array(c), np.array([[p00, p01], [p01, p11]])
        return np.array(c), project_psd((self._prior_covariance - gram)[None])[0]

    def _affine_form_rows(self, queries: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``(c (B, m+1), Sigma (B, m+1, m+1))`` for ``queries (B, n)``, one BLAS product."""
        batch, num_train, width = queries.shape[0], self.num_train, self._m + 1
        rows = self._kernel_vectors(queries).reshape(width * batch, num_train)
        w = self._factor_product(rows)
        c = self._mean_coefficients(rows, queries)
        return c, project_psd(self._prior_covariance - self._reduction(w, batch))

    def _reduction(self, w: FloatArray, batch: int | None = None) -> FloatArray:
        r""":math:`V_-^\top V_- - V_+^\top V_+` (exact: :math:`W^\top W`) of the factor product ``w
        ((m + 1) B, N)``, ``(B, m + 1, m + 1)`` (``batch=None``: ``(m + 1, m + 1)``); SYRK / einsum
        products, exactly symmetric."""
        split = self._variance.num_negative
        negative, positive = w[:, :split], w[:, split:]
        if batch is None:
            gram = negative @ negative.T
            return gram if split == self.num_train else gram - positive @ positive.T
        negative = negative.reshape(self._m + 1, batch, split)
        positive = positive.reshape(self._m + 1, batch, self.num_train - split)
        gram = np.einsum("ibn,jbn->bij", negative, negative)
        if split < self.num_train:
            gram -= np.einsum("ibn,jbn->bij", positive, positive)
        return gram


def load_posterior(
    path: str | os.PathLike[str], *, prior_mean: PriorMean | None = None
) -> AffinePosterior:
    r"""Load a file written by :func:`~flatgp_torch.gp.export.export_posterior` (numpy only; never unpickles).

    :param path: the ``.safetensors`` file.
    :param prior_mean: required for an ``AffineMean`` exported without a system ``spec`` (and
        overrides the system rebuilt from one): ``fn(z (B, n)) -> (alpha (B,), beta (B, m))``.
        It must reproduce the exported prior mean at the training inputs. Without it, an
        ``AffineMean`` spec ``{"system": name, "params": {...}}`` is rebuilt with
        :func:`flatgp_torch.systems.make_system`.
    :raises ValueError: naming the file, if it is truncated, not a posterior file, of another
        schema version, fails its SHA-256 checksum, has inconsistent shapes, or if the prior
        mean is missing or inconsistent.
    """
    contents, header = read_posterior_file(path)
    return posterior_from_contents(contents, header, path, prior_mean)


def posterior_from_contents(
    contents: PosteriorFile, header: Mapping[str, Any], path: Any, prior_mean: PriorMean | None
) -> AffinePosterior:
    """The :class:`AffinePosterior` of a file's ``contents`` (``path`` names it in errors)."""
    try:
        resolved = resolve_prior_mean(contents.mean, prior_mean, contents.num_inputs)
        check_prior_mean(
            resolved,
            contents.mean.constant,
            contents.train_inputs,
            contents.prior_mean_train,
            contents.num_inputs,
        )
        return AffinePosterior(
            train_inputs=contents.train_inputs,
            weights=contents.weights,
            cholesky_factor=contents.cholesky_factor,
            alpha_kernel=contents.alpha_kernel,
            beta_kernels=contents.beta_kernels,
            num_inputs=contents.num_inputs,
            mean_constant=contents.mean.constant,
            prior_mean=resolved,
            metadata=header,
            variational_factor=contents.variational_factor,
            variance_jitter=0.0 if contents.variational_factor is None else contents.jitter,
        )
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{Path(path)}: {error}") from None
