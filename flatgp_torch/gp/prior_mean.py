r"""The prior mean of an exported posterior at load time: rebuilt from the file's spec (or the
caller's function), its single-query float path, and the check that it is the exported one.

The exported file stores :math:`m(X)` at its training (or inducing) inputs; the runtime rebuilds
:math:`m(z, u) = c + \hat\alpha(z) + \hat\beta(z) u` from the nominal model named in the file (or a
function the caller passes) and refuses one that differs by more than :math:`10^{-8}` (relative).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from flatgp_torch.gp.posterior_file import MeanSpec

__all__ = ["PriorMean", "check_prior_mean", "resolve_prior_mean", "single_query_prior_mean"]

FloatArray = NDArray[np.float64]
#: ``fn(z (B, n)) -> (alpha_hat (B,), beta_hat (B, m))``: a prior mean affine in ``u``.
PriorMean = Callable[[FloatArray], tuple[FloatArray, FloatArray]]


def check_prior_mean(
    prior_mean: Callable[[FloatArray], tuple[FloatArray, FloatArray]] | None,
    mean_constant: float,
    train_inputs: FloatArray,
    exported: FloatArray,
    num_inputs: int,
) -> None:
    """Refuse a prior mean ``fn(z (B, n)) -> (alpha (B,), beta (B, m))`` (plus ``mean_constant``)
    that does not reproduce the file's ``prior_mean_train`` (``exported``) at its training inputs."""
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


def resolve_prior_mean(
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
    r""":math:`(\hat\alpha, \hat\beta)` of ``make_system(spec["system"], spec["params"])``; of its
    flat output ``spec["output"]`` when the spec names one (a section of a multi-output file)."""
    from flatgp_torch.systems import make_system

    output = spec.get("output")
    return _SystemPriorMean(
        make_system(spec["system"], spec["params"]),
        num_inputs,
        None if output is None else int(output),
    )


class _SystemPriorMean:
    r"""A system's :math:`(\hat\alpha(z), \hat\beta(z))` (of flat output ``output``, or of its
    only one) as a :data:`PriorMean`, with the system's float path
    (:meth:`~flatgp_torch.systems.FlatSystem.alpha_beta_of_floats`) for one query."""

    def __init__(self, system: Any, num_inputs: int, output: int | None = None) -> None:
        self.system = system
        self.num_inputs = num_inputs
        self.output = output

    def __call__(self, z: FloatArray) -> tuple[FloatArray, FloatArray]:
        alpha_hat, beta_hat = np.asarray(self.system.alpha(z)), np.asarray(self.system.beta(z))
        if self.output is not None:
            alpha_hat, beta_hat = alpha_hat[..., self.output], beta_hat[..., self.output, :]
        return alpha_hat, beta_hat.reshape(z.shape[0], self.num_inputs)

    def of_floats(self, z: list[float]) -> tuple[float, list[float]]:
        alpha_hat, beta_hat = self.system.alpha_beta_of_floats(z)
        if self.output is not None:
            return alpha_hat[self.output], list(beta_hat[self.output])
        return alpha_hat, [beta_hat]


def single_query_prior_mean(
    prior_mean: PriorMean, num_inputs: int
) -> Callable[[list[float]], tuple[float, list[float]]]:
    """``fn(z floats) -> (alpha_hat, [beta_hat_1..m])`` for one query of ``prior_mean``."""
    if isinstance(prior_mean, _SystemPriorMean):
        return prior_mean.of_floats

    def of_floats(z: list[float]) -> tuple[float, list[float]]:
        alpha_hat, beta_hat = prior_mean(np.array([z]))
        return float(np.asarray(alpha_hat).reshape(1)[0]), np.reshape(beta_hat, num_inputs).tolist()

    return of_floats
