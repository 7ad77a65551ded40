r"""Numpy runtime of the inverse GP of [5]: the correction :math:`g(z, v)` and its derivative in :math:`v`.

The robust LQR of Greeff & Schoellig (L-CSS 2021) learns the correction of the nominal model's
inverse in flat-input units: with :math:`\hat\psi` the nominal model's flat input,

.. math::

    v_{cmd} = \hat\psi(z, u) = v + g(z, v),

so that the input realising a desired flat input :math:`v` is
:math:`u = \hat\psi^{-1}(z, v + g(z, v))`. :math:`g` has a GP prior with mean :math:`m`
(constant) and the squared-exponential ARD kernel on :math:`x = (z, v) \in \mathbb R^{n+1}`,

.. math::

    k(x, x') = s \exp\Big(-\tfrac12 \sum_{d=1}^{n+1} \frac{(x_d - x'_d)^2}{\ell_d^2}\Big).

With training inputs :math:`X`, :math:`L L^\top = K_{XX} + \sigma_n^2 I` and
:math:`\alpha = (K_{XX} + \sigma_n^2 I)^{-1}(y - m)`, the latent posterior at :math:`x` is
:math:`\mu(x) = m + k_x^\top\alpha`, :math:`\sigma^2(x) = s - \|L^{-1}k_x\|^2`. The derivative
process :math:`\partial g/\partial v` is jointly Gaussian with :math:`g` (the SE kernel is
smooth); with :math:`v` the last coordinate, :math:`\ell_v = \ell_{n+1}`,

.. math::

    \frac{\partial k(x, X_i)}{\partial v} = -\frac{v - X_{i,v}}{\ell_v^2}\,k(x, X_i), \qquad
    \frac{\partial^2 k(x, x')}{\partial v\,\partial v'}\Big|_{x' = x} = \frac{s}{\ell_v^2}, \qquad
    \frac{\partial k(x, x')}{\partial v'}\Big|_{x' = x} = 0,

so, with :math:`d_x = \partial k_x / \partial v`,

.. math::

    \frac{\partial\mu}{\partial v} = d_x^\top\alpha, \qquad
    \operatorname{Var}\Big[\frac{\partial g}{\partial v}\Big] = \frac{s}{\ell_v^2}
        - \|L^{-1}d_x\|^2, \qquad
    \operatorname{Cov}\Big[g, \frac{\partial g}{\partial v}\Big] = -(L^{-1}k_x)^\top(L^{-1}d_x),

one product of :math:`L^{-1}` (computed once, at construction) with :math:`[k_x, d_x]`. All are latent
(noise-free) quantities. This module is numpy-only (it never imports torch); the arrays come
from :func:`flatgp_torch.gp.inverse_model.inverse_posterior_arrays`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_triangular

from flatgp_torch.gp.variance_factor import lower_triangular_rows

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class InversePrediction:
    r"""The inverse GP at one or a batch of queries (shapes ``()`` or ``(B,)``).

    Attributes:
        mean: :math:`\mu = E[g]`.
        variance: :math:`\sigma^2 = \operatorname{Var}[g]`.
        mean_derivative: :math:`\partial\mu/\partial v`.
        derivative_variance: :math:`\operatorname{Var}[\partial g/\partial v]`.
        covariance: :math:`\operatorname{Cov}[g, \partial g/\partial v]`.
    """

    mean: FloatArray
    variance: FloatArray
    mean_derivative: FloatArray
    derivative_variance: FloatArray
    covariance: FloatArray


class InversePosterior:
    r"""Posterior of the inverse correction :math:`g(z, v)` with its :math:`v`-derivative (module docstring).

    Args:
        train_inputs: ``(N, n + 1)`` training inputs :math:`X = [z, v]`.
        weights: ``(N,)`` :math:`\alpha = (K_{XX} + \sigma_n^2 I)^{-1}(y - m)`.
        cholesky: ``(N, N)`` lower-triangular :math:`L`, :math:`LL^\top = K_{XX} + \sigma_n^2 I`.
        lengthscale: ``(n + 1,)`` ARD lengthscales :math:`\ell` (the last one is :math:`v`'s).
        outputscale: :math:`s > 0`.
        mean_constant: :math:`m`.
        noise_variance: :math:`\sigma_n^2`, the likelihood's noise (carried, not added: the
            predictions are latent; the authors' controller adds it to :math:`\sigma^2`).
    """

    def __init__(
        self,
        train_inputs: ArrayLike,
        weights: ArrayLike,
        cholesky: ArrayLike,
        lengthscale: ArrayLike,
        outputscale: float,
        mean_constant: float = 0.0,
        noise_variance: float = 0.0,
    ) -> None:
        inputs = np.asarray(train_inputs, dtype=np.float64)
        if inputs.ndim != 2 or inputs.shape[0] < 1 or inputs.shape[1] < 2:
            raise ValueError(f"train_inputs must have shape (N, n + 1), got {inputs.shape}")
        num_train, width = inputs.shape
        weights = np.asarray(weights, dtype=np.float64)
        cholesky = np.asarray(cholesky, dtype=np.float64)
        lengthscale = np.asarray(lengthscale, dtype=np.float64).reshape(-1)
        if weights.shape != (num_train,):
            raise ValueError(f"weights must have shape ({num_train},), got {weights.shape}")
        if cholesky.shape != (num_train, num_train):
            raise ValueError(
                f"cholesky must have shape ({num_train}, {num_train}), got {cholesky.shape}"
            )
        if not np.all(np.diag(cholesky) > 0.0) or np.any(np.triu(cholesky, 1) != 0.0):
            raise ValueError("cholesky must be lower triangular with a positive diagonal")
        if lengthscale.shape != (width,) or not np.all(lengthscale > 0.0):
            raise ValueError(f"lengthscale must be {width} positive numbers, got {lengthscale}")
        if not (np.isfinite(outputscale) and outputscale > 0.0):
            raise ValueError(f"outputscale must be a positive finite number, got {outputscale}")
        if not (np.isfinite(noise_variance) and noise_variance >= 0.0):
            raise ValueError(f"noise_variance must be finite and >= 0, got {noise_variance}")
        arrays = (inputs, weights, cholesky, lengthscale)
        if not all(np.all(np.isfinite(a)) for a in arrays) or not np.isfinite(mean_constant):
            raise ValueError("the inverse posterior's arrays must be finite")
        self._scaled_inputs = inputs / lengthscale
        self._scaled_inputs_t = np.ascontiguousarray(self._scaled_inputs.T)  # (n + 1, N)
        self._weights = weights
        # L^{-1}, once: per query, a product with it is faster than a triangular solve with the
        # few right-hand sides of one step (BLAS-3 instead of a latency-bound substitution).
        self._inverse_factor_t = np.ascontiguousarray(
            solve_triangular(cholesky, np.eye(num_train), lower=True, check_finite=False).T
        )
        self._inverse_lengthscale = 1.0 / lengthscale
        self._outputscale = float(outputscale)
        self._mean_constant = float(mean_constant)
        self._derivative_prior = self._outputscale / float(lengthscale[-1]) ** 2
        self._noise_variance = float(noise_variance)

    @property
    def noise_variance(self) -> float:
        r"""The likelihood's noise variance :math:`\sigma_n^2`."""
        return self._noise_variance

    @property
    def state_dim(self) -> int:
        """Flat-state dimension :math:`n` (inputs are :math:`(z, v)`, ``n + 1`` columns)."""
        return self._scaled_inputs.shape[1] - 1

    @property
    def num_train(self) -> int:
        """Number of training points :math:`N`."""
        return self._scaled_inputs.shape[0]

    def _whitened(self, rows: FloatArray) -> FloatArray:
        r""":math:`L^{-1}` times each row of ``rows (R, N)``, C-ordered: for the two rows of one
        query :func:`~flatgp_torch.gp.variance_factor.lower_triangular_rows` (overwriting them)
        with :math:`L^{-1}` in Fortran order, the transpose of the C-ordered :math:`L^{-\top}`;
        for a batch one GEMM."""
        if rows.shape[0] != 2:
            return rows @ self._inverse_factor_t
        return lower_triangular_rows(self._inverse_factor_t.T, rows)

    def predict(self, z: ArrayLike, v: ArrayLike) -> InversePrediction:
        r"""Mean, variance and :math:`v`-derivative of :math:`g` at ``z`` ``(n,)`` / ``(B, n)``, ``v`` ``()`` / ``(B,)``.

        Example:
            >>> post = InversePosterior([[0.0, 0.0]], [1.0], [[1.0]], [1.0, 2.0], 1.0)
            >>> p = post.predict([0.0], 2.0)  # k = exp(-1/2), dk/dv = -(2/4) k
            >>> round(float(p.mean), 6), round(float(p.mean_derivative), 6)
            (0.606531, -0.303265)
        """
        z = np.asarray(z, dtype=np.float64)
        v = np.asarray(v, dtype=np.float64)
        single = z.ndim == 1
        if single and v.ndim == 0 and z.shape[0] == self.state_dim:
            return self._predict_one(z, float(v))
        queries = np.column_stack([np.atleast_2d(z), np.atleast_1d(v)])
        if queries.shape[1] != self._scaled_inputs.shape[1]:
            raise ValueError(
                f"z must have {self.state_dim} components per query, got shape {z.shape}"
            )
        scaled = queries * self._inverse_lengthscale
        difference = scaled[:, None, :] - self._scaled_inputs[None, :, :]  # (B, N, n + 1)
        kernel = self._outputscale * np.exp(-0.5 * np.einsum("bnd,bnd->bn", difference, difference))
        derivative = -difference[:, :, -1] * self._inverse_lengthscale[-1] * kernel
        batch = kernel.shape[0]
        whitened = self._whitened(np.concatenate([kernel, derivative]))
        white_k, white_d = whitened[:batch], whitened[batch:]
        result = InversePrediction(
            mean=self._mean_constant + kernel @ self._weights,
            variance=np.maximum(self._outputscale - np.sum(white_k**2, axis=1), 0.0),
            mean_derivative=derivative @ self._weights,
            derivative_variance=np.maximum(
                self._derivative_prior - np.sum(white_d**2, axis=1), 0.0
            ),
            covariance=-np.sum(white_k * white_d, axis=1),
        )
        if single:
            return InversePrediction(*(field[0] for field in vars(result).values()))
        return result

    def _predict_one(self, z: FloatArray, v: float) -> InversePrediction:
        """:meth:`predict` of one query (the per-step path of the robust LQR): the same products
        on ``(N,)`` rows, the results as Python floats."""
        query = np.append(z, v) * self._inverse_lengthscale
        difference = self._scaled_inputs_t - query[:, None]  # x_i - x, scaled: (n + 1, N)
        np.square(difference[:-1], out=difference[:-1])
        r2 = difference[:-1].sum(axis=0)
        offset = difference[-1]  # (X_{i,v} - v) / l_v
        r2 += offset * offset
        kernel = np.exp(-0.5 * r2)
        kernel *= self._outputscale
        rows = np.stack([kernel, offset * (self._inverse_lengthscale[-1] * kernel)])
        mean, mean_derivative = (rows @ self._weights).tolist()
        white_k, white_d = self._whitened(rows)
        return InversePrediction(
            mean=self._mean_constant + mean,
            variance=max(self._outputscale - float(white_k @ white_k), 0.0),
            mean_derivative=mean_derivative,
            derivative_variance=max(self._derivative_prior - float(white_d @ white_d), 0.0),
            covariance=-float(white_k @ white_d),
        )
