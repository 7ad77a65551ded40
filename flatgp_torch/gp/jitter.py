r"""Bounded escalation of the diagonal jitter of the Cholesky factorisations during a fit."""

from __future__ import annotations

import warnings
from collections.abc import Callable

import gpytorch
import torch
from linear_operator.utils.errors import NotPSDError
from linear_operator.utils.warnings import NumericalWarning

__all__ = ["JITTER_LADDER", "JitterEscalation"]

JITTER_LADDER = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4)
"""Diagonal jitters tried in turn (those below gpytorch's default for the dtype are skipped)."""


class JitterEscalation:
    r"""Bounded jitter escalation for the Cholesky factorisations of a fit.

    Each step runs with gpytorch's ``cholesky_jitter`` set to the current rung of
    :data:`JITTER_LADDER` and one try, so a factorisation that fails without jitter is retried
    once with that jitter. If it still fails (``NotPSDError``), the step is repeated on the next
    rung, which is kept for the rest of the fit; past the last rung a ``RuntimeError`` names N and
    the jitter values tried. :attr:`used` is the largest jitter that was actually added.

    :param dtype: dtype of the model (float32 starts at gpytorch's float32 default, 1e-6).
    :param num_data: N, for the error message.
    """

    def __init__(self, dtype: torch.dtype, num_data: int) -> None:
        default = gpytorch.settings.cholesky_jitter.value(dtype)
        self.ladder = tuple(j for j in JITTER_LADDER if j >= default) or (default,)
        self.num_data = num_data
        self.rung = 0
        self.used = 0.0

    def run(self, step: Callable[[], torch.Tensor]) -> torch.Tensor:
        """``step()`` under the current jitter, escalated until its factorisations succeed."""
        while True:
            jitter = self.ladder[self.rung]
            try:
                with (
                    gpytorch.settings.cholesky_jitter(float_value=jitter, double_value=jitter),
                    gpytorch.settings.cholesky_max_tries(1),
                    warnings.catch_warnings(record=True) as caught,
                ):
                    warnings.simplefilter("always", NumericalWarning)
                    result = step()
            except NotPSDError as error:
                if self.rung == len(self.ladder) - 1:
                    tried = ", ".join(f"{j:.0e}" for j in self.ladder)
                    raise RuntimeError(
                        f"the training covariance of N={self.num_data} points is not positive definite "
                        f"even with diagonal jitter {tried}; check for duplicated inputs, a noise "
                        f"lower bound that is too small, or a kernel that is not PSD"
                    ) from error
                self.rung += 1
                continue
            for caught_warning in caught:
                if issubclass(caught_warning.category, NumericalWarning):
                    self.used = max(self.used, jitter)
                else:
                    warnings.warn(caught_warning.message, caught_warning.category, stacklevel=2)
            return result
