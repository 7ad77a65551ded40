r"""Frobenius-nearest positive semidefinite matrix of a symmetric one, for the posterior and the filter.

The projection of a symmetric :math:`\Sigma = V \Lambda V^\top` onto the PSD cone in the
Frobenius norm is :math:`V \max(\Lambda, 0) V^\top` (Higham 1988): PSD matrices are unchanged
and only the negative eigenvalues -- round-off, for a GP posterior covariance -- are removed.
For :math:`2 \times 2` matrices it has a closed form, written once for Python floats (one
control step, where numpy's per-call overhead would dominate) and numpy arrays (a batch).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = ["project_psd", "project_psd_2x2"]


def project_psd_2x2(s00: Any, s01: Any, s11: Any, xp: Any = np) -> tuple[Any, Any, Any]:
    r"""Projection of :math:`\Sigma = [[s_{00}, s_{01}], [s_{01}, s_{11}]]` onto the PSD cone.

    With the eigenvalues :math:`\lambda_\pm = \tfrac12 (s_{00} + s_{11}) \pm r`,
    :math:`r = \sqrt{\tfrac14 (s_{00} - s_{11})^2 + s_{01}^2}`, the result is :math:`\Sigma`
    itself if :math:`\lambda_- \ge 0`, zero if :math:`\lambda_+ \le 0`, and otherwise

    .. math::

        \lambda_+ v_+ v_+^\top = \frac{\lambda_+}{\lambda_+ - \lambda_-}\,(\Sigma - \lambda_- I),

    since :math:`\Sigma - \lambda_- I = (\lambda_+ - \lambda_-) v_+ v_+^\top`. ``xp`` is numpy for
    arrays or :data:`~flatgp_torch._array.SCALAR_MATH` for Python floats. Returns ``(p00, p01, p11)``.
    """
    centre = 0.5 * (s00 + s11)
    radius = xp.sqrt(0.25 * (s00 - s11) * (s00 - s11) + s01 * s01)
    lam_plus = centre + radius
    lam_minus = centre - radius
    keep = lam_minus >= 0.0
    unchanged_or_zero = keep | (lam_plus <= 0.0)  # otherwise rank one, with radius > 0
    scale = xp.where(
        unchanged_or_zero, 0.0, lam_plus / xp.where(unchanged_or_zero, 1.0, 2.0 * radius)
    )
    shift = xp.where(keep, 0.0, lam_minus)
    factor = xp.where(keep, 1.0, scale)
    return factor * (s00 - shift), factor * s01, factor * (s11 - shift)


def project_psd(sigma: NDArray[np.float64]) -> NDArray[np.float64]:
    r"""Project each symmetric ``sigma (B, k, k)`` onto the PSD cone, in place.

    ``k == 2`` in closed form (:func:`project_psd_2x2`); larger ``k`` by clipping the negative
    eigenvalues of the matrices that have any. PSD matrices are returned unchanged.
    """
    if sigma.shape[-1] == 2:
        p00, p01, p11 = project_psd_2x2(sigma[:, 0, 0], sigma[:, 0, 1], sigma[:, 1, 1])
        sigma[:, 0, 0], sigma[:, 1, 1] = p00, p11
        sigma[:, 0, 1] = sigma[:, 1, 0] = p01
        return sigma
    indefinite = np.linalg.eigvalsh(sigma)[:, 0] < 0.0
    if np.any(indefinite):
        values, vectors = np.linalg.eigh(sigma[indefinite])
        projected = (vectors * np.maximum(values, 0.0)[:, None, :]) @ np.swapaxes(vectors, -1, -2)
        sigma[indefinite] = 0.5 * (projected + np.swapaxes(projected, -1, -2))
    return sigma
