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

The file format is :mod:`flatgp_torch.gp.posterior_file`, the export from gpytorch
:mod:`flatgp_torch.gp.export`; loading and querying need numpy, scipy and safetensors only.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg.blas import dtrmm
from scipy.linalg.lapack import dtrtri

from flatgp_torch._array import SCALAR_MATH
from flatgp_torch._psd import project_psd, project_psd_2x2
from flatgp_torch.control.affine_form import AffineForm
from flatgp_torch.gp.np_kernels import (
    StationaryKernel,
    profile_of_squared_distance,
    squared_distances,
)
from flatgp_torch.gp.posterior_file import MeanSpec, read_posterior_file

__all__ = ["AffinePosterior", "PriorMean", "load_posterior"]

FloatArray = NDArray[np.float64]
#: ``fn(z (B, n)) -> (alpha_hat (B,), beta_hat (B, m))``: a prior mean affine in ``u``.
PriorMean = Callable[[FloatArray], tuple[FloatArray, FloatArray]]

#: Up to this many training points the factor fits in cache and a dense matmul beats TRMM.
_DENSE_PRODUCT_MAX_N = 512
#: Bytes of each (m + 1) x B x N temporary of a batched query: chunks of queries small enough
#: for the element-wise kernel work to stay in cache (measured: 2 MiB beats 32 MiB by ~1.5x).
_BATCH_CHUNK_BYTES = 2 * 2**20
#: ...but at least this many queries per chunk, so that TRMM stays BLAS-3 efficient at large N.
_BATCH_CHUNK_MIN_ROWS = 128


class AffinePosterior:
    r"""Latent GP posterior :math:`\psi(z, u) \mid \mathcal{D}` in the affine form of eqs. 11-12.

    Usually obtained from :func:`load_posterior`. Everything that does not depend on the query
    is precomputed here: :math:`L^{-1}` (Fortran order, for one BLAS product per query), the
    scaled training inputs of each block kernel and the training inputs :math:`u_{ij}`.

    :param train_inputs: ``(N, n + m)`` training inputs :math:`[z_i, u_i]`.
    :param weights: ``(N,)`` :math:`a = (K + \sigma^2 I)^{-1} (y - m(X))`.
    :param cholesky_factor: ``(N, N)`` lower-triangular :math:`L`, :math:`L L^\top = K + \sigma^2 I`.
    :param alpha_kernel: :math:`k_\alpha`.
    :param beta_kernels: one :math:`k_\beta` shared by all inputs, or one per input.
    :param num_inputs: ``m``, the trailing columns of ``train_inputs`` that are ``u``.
    :param mean_constant: constant added to :math:`c_0` (a folded ``ConstantMean``).
    :param prior_mean: affine prior mean ``fn(z (B, n)) -> (alpha (B,), beta (B, m))`` or None.
    :param metadata: the file's metadata, exposed as :attr:`metadata`.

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
        self._weights = np.ascontiguousarray(weights, dtype=np.float64)
        self._inverse_factor = _lower_triangular_inverse(cholesky_factor)
        self._mean_offset = np.zeros(num_inputs + 1)
        self._mean_offset[0] = mean_constant
        self._mean_constant = float(mean_constant)
        self._prior_variances = np.diag(self._prior_covariance).tolist()
        self._prior_mean = prior_mean
        self._prior_mean_of_floats = (
            None if prior_mean is None else _single_query_prior_mean(prior_mean, num_inputs)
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
        """``N``, the number of training points."""
        return self._weights.shape[0]

    @property
    def metadata(self) -> dict[str, Any]:
        """The file's JSON metadata (schema, kernel spec, mean spec, user metadata, ...)."""
        return self._metadata

    def affine_form(self, z: ArrayLike) -> AffineForm:
        r"""The :class:`~flatgp_torch.control.affine_form.AffineForm` ``(c, Sigma)`` at ``z``.

        :math:`\mu(z, u) = c_0 + c_{1:}^\top u` and :math:`\sigma^2(z, u) = [1, u] \Sigma [1, u]^\top`.

        :param z: ``(n,)`` or ``(B, n)``.
        :returns: ``c`` of shape ``(..., m + 1)`` and symmetric PSD ``Sigma`` ``(..., m + 1, m + 1)``.
        """
        queries = self._as_queries(z)
        if queries.ndim == 1:
            return AffineForm._make(self._affine_form_one(queries, queries.tolist()))
        bytes_per_row = 8 * (self._m + 1) * self.num_train
        rows = max(_BATCH_CHUNK_MIN_ROWS, _BATCH_CHUNK_BYTES // bytes_per_row)
        parts = [
            self._affine_form_rows(queries[start : start + rows])
            for start in range(0, queries.shape[0], rows)
        ]
        c, sigma = zip(*parts, strict=True)
        return AffineForm(np.concatenate(c), np.concatenate(sigma))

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
        c, sigma = self.affine_form(z)
        u_arr = np.asarray(u, dtype=np.float64)
        if self._m == 1 and (u_arr.ndim == 0 or (u_arr.ndim == 1 and u_arr.shape != (1,))):
            u_arr = u_arr[..., None]
        if u_arr.ndim == 0 or u_arr.shape[-1] != self._m:
            raise ValueError(
                f"u must have a trailing axis of length m={self._m}, got shape {np.shape(u)}"
            )
        u_bar = np.concatenate([np.ones((*u_arr.shape[:-1], 1)), u_arr], axis=-1)
        mean = np.einsum("...i,...i->...", c, u_bar)
        var = np.einsum("...i,...ij,...j->...", u_bar, sigma, u_bar)
        return mean, np.maximum(var, 0.0)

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

    def _whiten(self, rows: FloatArray) -> FloatArray:
        r""":math:`(L^{-1} k)^\top` of C-ordered ``rows (R, N)``, one BLAS product, C-ordered ``(R, N)``."""
        if self.num_train <= _DENSE_PRODUCT_MAX_N:
            return rows @ self._inverse_factor.T  # L^{-1} is Fortran-ordered: its .T is C-ordered
        return dtrmm(1.0, self._inverse_factor, rows.T, lower=1).T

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
        floats. The Gram matrix :math:`W^\top W` is one SYRK (``w @ w.T``), exactly symmetric."""
        rows = self._kernel_vectors(query[None])[:, 0]  # (m + 1, N)
        w = self._whiten(rows)
        c = (rows @ self._weights).tolist()
        c[0] += self._mean_constant
        if self._prior_mean_of_floats is not None:
            alpha_hat, beta_hat = self._prior_mean_of_floats(components)
            c[0] += alpha_hat
            for j, beta_j in enumerate(beta_hat, start=1):
                c[j] += beta_j
        gram = w @ w.T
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
        w = self._whiten(rows).reshape(width, batch, num_train)
        c = self._mean_coefficients(rows, queries)
        # einsum sums w_i w_j and w_j w_i in the same order: Sigma is exactly symmetric.
        sigma = self._prior_covariance - np.einsum("ibn,jbn->bij", w, w)
        return c, project_psd(sigma)


def _lower_triangular_inverse(factor: FloatArray) -> FloatArray:
    """:math:`L^{-1}` (LAPACK ``dtrtri``) in Fortran order, strict upper triangle zeroed.

    Only the lower triangle of ``factor`` is read. The dense-product path of a query needs
    the explicit zeros; TRMM ignores them.
    """
    inverse, info = dtrtri(factor, lower=1)
    if info != 0:
        raise ValueError(f"cholesky_factor is singular (LAPACK dtrtri info={info})")
    for column in range(1, inverse.shape[1]):
        inverse[:column, column] = 0.0
    return inverse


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
    try:
        resolved = _resolve_prior_mean(contents.mean, prior_mean, contents.num_inputs)
        _check_prior_mean(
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
        )
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"{Path(path)}: {error}") from None


def _resolve_prior_mean(
    mean: MeanSpec, prior_mean: PriorMean | None, num_inputs: int
) -> PriorMean | None:
    """The user's ``prior_mean``, else the system an affine ``mean`` names; None for the others."""
    if mean.kind != "affine":
        if prior_mean is not None:
            raise ValueError(f"prior_mean was given but the exported prior mean is {mean.kind}")
        return None
    if prior_mean is not None:
        return prior_mean
    if mean.system is None:
        raise ValueError(
            "the exported AffineMean has no system spec: pass load_posterior(path, prior_mean=fn) "
            "with fn(z (B, n)) -> (alpha (B,), beta (B, m))"
        )
    return _system_prior_mean(mean.system, num_inputs)


def _system_prior_mean(spec: Mapping[str, Any], num_inputs: int) -> PriorMean:
    r""":math:`(\hat\alpha, \hat\beta)` of ``make_system(spec["system"], spec["params"])``."""
    from flatgp_torch.systems import make_system

    return _SystemPriorMean(make_system(spec["system"], spec["params"]), num_inputs)


class _SystemPriorMean:
    r"""A system's :math:`(\hat\alpha(z), \hat\beta(z))` as a :data:`PriorMean`, with the system's
    float path (:meth:`~flatgp_torch.systems.FlatSystem.alpha_beta_of_floats`) for one query."""

    def __init__(self, system: Any, num_inputs: int) -> None:
        self.system = system
        self.num_inputs = num_inputs

    def __call__(self, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        alpha_hat = np.asarray(self.system.alpha(z))
        return alpha_hat, np.asarray(self.system.beta(z)).reshape(z.shape[0], self.num_inputs)

    def of_floats(self, z: list[float]) -> tuple[float, list[float]]:
        alpha_hat, beta_hat = self.system.alpha_beta_of_floats(z)
        return alpha_hat, [beta_hat]


def _single_query_prior_mean(
    prior_mean: PriorMean, num_inputs: int
) -> Callable[[list[float]], tuple[float, list[float]]]:
    """``fn(z floats) -> (alpha_hat, [beta_hat_1..m])`` for one query of ``prior_mean``."""
    if isinstance(prior_mean, _SystemPriorMean):
        return prior_mean.of_floats

    def of_floats(z: list[float]) -> tuple[float, list[float]]:
        alpha_hat, beta_hat = prior_mean(np.array([z]))
        return float(np.asarray(alpha_hat).reshape(1)[0]), np.reshape(beta_hat, num_inputs).tolist()

    return of_floats


def _check_prior_mean(
    prior_mean: PriorMean | None,
    mean_constant: float,
    train_inputs: FloatArray,
    exported: FloatArray,
    num_inputs: int,
) -> None:
    """Refuse a prior mean that does not reproduce the exported one at the training inputs."""
    rebuilt = np.full(train_inputs.shape[0], mean_constant)
    if prior_mean is not None:
        z, u = train_inputs[:, :-num_inputs], train_inputs[:, -num_inputs:]
        alpha_hat, beta_hat = (np.asarray(part, dtype=np.float64) for part in prior_mean(z))
        if alpha_hat.shape != rebuilt.shape or beta_hat.shape != u.shape:
            raise ValueError(
                f"prior_mean(z (B, n)) must return alpha (B,) and beta (B, {num_inputs}), "
                f"got {alpha_hat.shape} and {beta_hat.shape} for B={rebuilt.shape[0]}"
            )
        rebuilt += alpha_hat + np.einsum("ij,ij->i", beta_hat, u)
    deviation = float(np.max(np.abs(rebuilt - exported), initial=0.0))
    if not deviation <= 1e-8 * max(1.0, float(np.max(np.abs(exported), initial=0.0))):
        raise ValueError(
            f"the prior mean does not reproduce the exported one at the training inputs "
            f"(max deviation {deviation:.3g})"
        )
