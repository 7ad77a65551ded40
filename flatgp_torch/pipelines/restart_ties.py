r"""Restarts that end near-tied with the best one but elsewhere: a fit the data do not decide.

:func:`~flatgp_torch.fit_gp` keeps the restart with the highest objective :math:`\ell` per data
point (the marginal log-likelihood, plus the log prior with an outputscale prior). Restart
:math:`j` is *near-tied* with the best restart :math:`b` when, over the :math:`N` training points,

.. math:: N\,(\ell_b - \ell_j) \le \Delta = 1 \text{ nat}

(a likelihood ratio below :math:`e`, "not worth more than a bare mention" on the scale of Kass
& Raftery 1995), and it ended *elsewhere* when some hyperparameter :math:`\theta` (one element
of a constrained value, e.g. one lengthscale) differs by more than a factor :math:`r = 2`,

.. math:: \max_\theta \big|\log\tilde\theta_j - \log\tilde\theta_b\big| > \log r,

over the positive hyperparameters :math:`\tilde\theta`, each first raised or lowered to where
its effect on the kernel is negligible, so that two values that both have none compare equal:

* a lengthscale is capped at :math:`F = 10` times the spread (max - min) of its flat-state
  coordinate in the training inputs (the kernel is flat along that coordinate at either value);
* a block's outputscale is floored at :math:`\epsilon\,\sigma_n^2 / P` with :math:`\epsilon =
  0.01`, :math:`\sigma_n^2` the restart's noise variance and :math:`P` the block's mean input
  power (1 for the :math:`\alpha` block, :math:`\overline{u_j^2}` for :math:`\beta_j`,
  :math:`\sum_j \overline{u_j^2}` for one :math:`\beta` block shared by every input): below
  it, the block's share of the prior variance of a training target is under 1% of the noise's.

The data then support several posteriors that differ away from the training data, and which
restart wins can turn on rounding: on the paper config's exact-target fits torch's AVX2 and
AVX-512 kernels pick different restarts (``docs/experiments.md``, session 8). The training
summary lists such restarts under the fit's ``near_tied_restarts`` and warns; only exact GPs
are checked (a sparse GP's ELBO is a bound, not the marginal likelihood, and its restarts are
not compared), and only the forward GP of a plant with one flat output.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from flatgp_torch.report.labels import hyperparameter_rows

__all__ = [
    "DISTINCT_RATIO",
    "FLAT_LENGTHSCALE",
    "NEAR_TIE_NATS",
    "NEGLIGIBLE_VARIANCE",
    "near_tied_restarts",
    "restart_tie_warnings",
]

#: :math:`\Delta`: restarts within this many nats (in all, not per point) of the best are tied.
NEAR_TIE_NATS = 1.0
#: :math:`r`: a hyperparameter this many times larger or smaller than the best's is elsewhere.
DISTINCT_RATIO = 2.0
#: :math:`F`: lengthscales beyond this many times their coordinate's spread are all alike (flat).
FLAT_LENGTHSCALE = 10.0
#: :math:`\epsilon`: outputscales whose variance is below this share of the noise's are alike.
NEGLIGIBLE_VARIANCE = 0.01

_NOISE = "likelihood.noise_covar.noise"
_BETA_BLOCK = re.compile(r"beta_kernels\.(\d+)\.")


def _block_power(key: str, power: np.ndarray, beta_blocks: int) -> float:
    r"""The mean input power :math:`P` of the kernel block of an outputscale ``key``: 1 for the
    :math:`\alpha` block, :math:`\overline{u_j^2}` for input :math:`j`'s own :math:`\beta_j`
    block, :math:`\sum_j \overline{u_j^2}` for one :math:`\beta` block shared by every input
    (``beta_blocks`` is the number of :math:`\beta` blocks)."""
    found = _BETA_BLOCK.search(key)
    if found is None:
        return 1.0
    if beta_blocks == 1:
        return float(np.sum(power))
    return float(power[int(found.group(1))])


def _comparable(
    values: Mapping[str, Any], spreads: np.ndarray, power: np.ndarray
) -> dict[str, float]:
    """Readable rows of ``values``, each lengthscale capped and each outputscale floored
    (module docstring)."""
    cap = FLAT_LENGTHSCALE * spreads
    noise = float(np.ravel(values.get(_NOISE, [math.nan]))[0])
    beta_blocks = len({match.group(1) for key in values if (match := _BETA_BLOCK.search(key))})
    adjusted: dict[str, Any] = {}
    for key, value in values.items():
        array = np.asarray(value, dtype=np.float64)
        if key.endswith("lengthscale") and array.shape[-1:] == cap.shape:
            adjusted[key] = np.minimum(array, cap)
        elif key.endswith("outputscale") and math.isfinite(noise):
            floor = NEGLIGIBLE_VARIANCE * noise / _block_power(key, power, beta_blocks)
            adjusted[key] = np.maximum(array, floor)
        else:
            adjusted[key] = value
    return hyperparameter_rows(adjusted)


def near_tied_restarts(fit: Mapping[str, Any], z: ArrayLike, u: ArrayLike) -> list[dict[str, Any]]:
    """The near-tied restarts that ended elsewhere (module docstring), from a fit summary
    (``final_mll_per_point``, ``best_restart``, ``restart_hyperparameters``) and the fit's
    training inputs, flat states ``z`` ``(N, n)`` and inputs ``u`` ``(N,)`` or ``(N, m)``; best
    match first: ``restart``, ``gap_nats`` (:math:`N(\\ell_b - \\ell_j)`), and the
    hyperparameter (readable name) with the largest ratio and that ratio (:math:`\\ge 1`)."""
    objective = fit.get("final_mll_per_point")
    restarts = fit.get("restart_hyperparameters")
    if not objective or not restarts or len(restarts) != len(objective):
        return []
    z = np.asarray(z, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64).reshape(z.shape[0], -1)
    spreads, power = np.ptp(z, axis=0), np.mean(u**2, axis=0)
    best = int(fit["best_restart"])
    reference = _comparable(restarts[best], spreads, power)
    found = []
    for j, values in enumerate(restarts):
        gap = z.shape[0] * (objective[best] - objective[j])
        if j == best or not math.isfinite(gap) or gap > NEAR_TIE_NATS:
            continue
        rows = _comparable(values, spreads, power)
        ratios = {
            name: math.exp(abs(math.log(rows[name]) - math.log(value)))
            for name, value in reference.items()
            if value > 0.0 and rows.get(name, 0.0) > 0.0
        }
        if not ratios:
            continue
        name = max(ratios, key=ratios.__getitem__)
        if ratios[name] > DISTINCT_RATIO:
            found.append({"restart": j, "gap_nats": gap, "parameter": name, "ratio": ratios[name]})
    return sorted(found, key=lambda tie: tie["gap_nats"])


def restart_tie_warnings(label: str, ties: list[dict[str, Any]], best: int) -> list[str]:
    """The warning (none without ties) of the fit named ``label`` (e.g. ``"the exact-target
    fit"``), naming each near-tied restart, its gap and its most distant hyperparameter."""
    if not ties:
        return []
    listed = "; ".join(
        f"restart {t['restart']} ({t['gap_nats']:.2g} nats below it, {t['parameter']}"
        f" {t['ratio']:.3g}x apart)"
        for t in ties
    )
    return [
        f"{label} is not decided by the data: {listed} within {NEAR_TIE_NATS:g} nat of the best"
        f" (restart {best}); the posterior away from the training data depends on which one"
        " wins, and that can change with rounding (e.g. on another CPU)"
    ]
