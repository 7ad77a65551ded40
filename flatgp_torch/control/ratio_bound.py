r"""The ratio of two Gaussians: its exact CDF (Hinkley 1969) and the symmetric bound of [5].

Let :math:`X \sim \mathcal N(\mu_x, \sigma_x^2)` and :math:`Y \sim \mathcal N(\mu_y, \sigma_y^2)`
be jointly Gaussian with correlation :math:`\rho`, :math:`|\rho| < 1`, and :math:`Z = X / Y`.

**CDF.** For any :math:`z`, :math:`Z \le z` exactly when :math:`W = X - zY \le 0` with
:math:`Y > 0`, or :math:`W \ge 0` with :math:`Y < 0`. :math:`(W, Y)` is Gaussian with

.. math::

    \mu_W = \mu_x - z\mu_y, \quad
    \sigma_W^2 = \sigma_x^2 - 2\rho z\sigma_x\sigma_y + z^2\sigma_y^2, \quad
    r = \operatorname{corr}(W, Y) = \frac{\rho\sigma_x - z\sigma_y}{\sigma_W},

so with :math:`h = -\mu_W/\sigma_W`, :math:`k = \mu_y/\sigma_y` and the standard bivariate
normal CDF :math:`\Phi_2(\cdot, \cdot; \varrho)`,

.. math::

    F_Z(z) = \Phi_2(h, k; -r) + \Phi_2(-h, -k; -r),

which is Hinkley's (1969) closed form. Owen's (1956) identity writes :math:`\Phi_2` with Owen's
:math:`T(h, a) = \frac{1}{2\pi}\int_0^a \frac{e^{-h^2(1+x^2)/2}}{1+x^2}\,dx`:

.. math::

    \Phi_2(h, k; \varrho) = \tfrac12\Phi(h) + \tfrac12\Phi(k) - T(h, a_h) - T(k, a_k) - \beta,
    \quad a_h = \frac{k - \varrho h}{h\sqrt{1-\varrho^2}}, \
    a_k = \frac{h - \varrho k}{k\sqrt{1-\varrho^2}},

:math:`\beta = 0` if :math:`hk > 0` or (:math:`hk = 0` and :math:`h + k \ge 0`), else
:math:`\tfrac12`. :math:`T` is even in :math:`h` and :math:`a_h, a_k, \beta` are unchanged
under :math:`(h, k) \to (-h, -k)`, so the two terms add up to

.. math::

    F_Z(z) = 1 - 2\,\big[T(h, a_h) + T(k, a_k) + \beta\big]_{\varrho = -r},

two calls of ``scipy.special.owens_t``. On the axes the limits are
:math:`T(h, a_h) + T(0, a_k) + \beta \to T(h, -\varrho/\sqrt{1-\varrho^2}) + \tfrac14` for
:math:`k = 0` (symmetrically for :math:`h = 0`) and :math:`\tfrac14 - \arcsin(\varrho)/(2\pi)`
for :math:`h = k = 0`.

**Density** (Hinkley's eq. 1), with :math:`a(z)^2 = z^2/\sigma_x^2 - 2\rho z/(\sigma_x\sigma_y)
+ 1/\sigma_y^2`, :math:`b(z) = \mu_x z/\sigma_x^2 - \rho(\mu_x + \mu_y z)/(\sigma_x\sigma_y)
+ \mu_y/\sigma_y^2`, :math:`c = \mu_x^2/\sigma_x^2 - 2\rho\mu_x\mu_y/(\sigma_x\sigma_y)
+ \mu_y^2/\sigma_y^2`, :math:`q = \sqrt{1-\rho^2}`:

.. math::

    f_Z(z) = \frac{b\,e^{(b^2 - c a^2)/(2q^2a^2)}}{\sqrt{2\pi}\,\sigma_x\sigma_y a^3}
    \Big[2\Phi\Big(\frac{b}{q a}\Big) - 1\Big]
    + \frac{q}{\pi\sigma_x\sigma_y a^2} e^{-c/(2q^2)}.

**Degenerate cases.** :math:`\sigma_y = 0`: :math:`Z = X/\mu_y` is Gaussian,
:math:`\mathcal N(\mu_x/\mu_y, \sigma_x^2/\mu_y^2)`. :math:`\sigma_x = 0`: :math:`Z = \mu_x / Y`
(identically 0 if :math:`\mu_x = 0`). Both zero: :math:`Z = \mu_x/\mu_y` is deterministic.
:math:`Y \equiv 0` has no ratio: every probability of a finite interval is 0.

**The bound of [5].** The robust LQR of Greeff & Schoellig (L-CSS 2021) needs the smallest
:math:`c \ge 0` with

.. math::

    P(c) = \Pr\{|Z| \le c\} = F_Z(c) - F_Z(-c) = p

(their ``bound_computation(0, 1 + dmu/dv, sigma^2, Var[dg/dv], 0, sqrt(1 - delta), c0)``):
:math:`P` increases from :math:`P(0) = 0` (for :math:`\sigma_x > 0`) to 1, with derivative
:math:`f_Z(c) + f_Z(-c)`. :func:`ratio_bound` solves it with safeguarded Newton steps inside
the bracket :math:`[0, c_0]`, started at
:math:`c = q\,\sigma_x/|\mu_y| \cdot \sqrt{1 + (q\sigma_y/\mu_y)^2}`,
:math:`q = \Phi^{-1}(\frac{1+p}{2})`: the Gaussian answer (exact for :math:`\sigma_y = 0`,
:math:`\mu_x = 0`) widened by the denominator's spread. It returns :math:`c_0` with
``attained=False`` when :math:`P(c_0) < p` (a heavy tail: the derivative of the learned inverse
map may be near 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from scipy.special import ndtri, owens_t

#: The cap of the bound in the authors' code (``c0=100.0`` of ``RobustLQR``).
DEFAULT_CAP = 100.0
#: Absolute tolerance on the probability at the returned bound.
PROBABILITY_TOLERANCE = 1e-12
_MAX_STEPS = 100
_AXIS = 1e-150
_SQRT2 = math.sqrt(2.0)
_SQRT2PI = math.sqrt(2.0 * math.pi)


def _normal_cdf(x: float) -> float:
    r""":math:`\Phi(x)` by ``erfc`` (accurate in both tails)."""
    return 0.5 * math.erfc(-x / _SQRT2)


def _owen_sum(h: float, k: float, rho: float) -> float:
    r""":math:`T(h, a_h) + T(k, a_k) + \beta` of Owen's identity, with its limits on the axes."""
    q = math.sqrt(1.0 - rho * rho)
    # |x| < _AXIS: on the axis (the limits are continuous; a_h, a_k would overflow).
    on_h, on_k = abs(h) < _AXIS, abs(k) < _AXIS
    if on_h and on_k:
        return 0.25 - math.asin(rho) / (2.0 * math.pi)
    if on_k:
        return float(owens_t(h, -rho / q)) + 0.25
    if on_h:
        return float(owens_t(k, -rho / q)) + 0.25
    beta = 0.0 if h * k > 0.0 else 0.5
    return float(owens_t(h, (k - rho * h) / (h * q)) + owens_t(k, (h - rho * k) / (k * q))) + beta


def _check(std_x: float, std_y: float, rho: float) -> None:
    if not (std_x >= 0.0 and std_y >= 0.0):
        raise ValueError(f"standard deviations must be >= 0, got std_x={std_x}, std_y={std_y}")
    if not abs(rho) < 1.0:
        raise ValueError(f"the correlation must satisfy |rho| < 1, got {rho}")


def ratio_cdf(
    z: float, mean_x: float, mean_y: float, std_x: float, std_y: float, rho: float = 0.0
) -> float:
    r""":math:`F_Z(z) = \Pr\{X / Y \le z\}` (module docstring), exact up to rounding.

    Example:
        >>> round(ratio_cdf(1.0, 0.0, 0.0, 1.0, 1.0), 12)  # Cauchy: 1/2 + atan(1)/pi
        0.75
    """
    _check(std_x, std_y, rho)
    return _cdf(z, mean_x, mean_y, std_x, std_y, rho)


def _cdf(z: float, mean_x: float, mean_y: float, std_x: float, std_y: float, rho: float) -> float:
    """:func:`ratio_cdf` without the argument checks (the per-step path)."""
    if std_y == 0.0:
        if mean_y == 0.0:
            return math.nan
        if std_x == 0.0:
            return 1.0 if mean_x / mean_y <= z else 0.0
        # Z = X / mu_y is Gaussian N(mu_x / mu_y, std_x^2 / mu_y^2).
        return _normal_cdf((z - mean_x / mean_y) * abs(mean_y) / std_x)
    if std_x == 0.0:
        return _reciprocal_cdf(z, mean_x, mean_y, std_y)
    mean_w = mean_x - z * mean_y
    std_w = math.sqrt(
        max(std_x * std_x - 2.0 * rho * z * std_x * std_y + z * z * std_y * std_y, 0.0)
    )
    h = -mean_w / std_w
    k = mean_y / std_y
    corr = (rho * std_x - z * std_y) / std_w
    return min(max(1.0 - 2.0 * _owen_sum(h, k, -corr), 0.0), 1.0)


def _reciprocal_cdf(z: float, mean_x: float, mean_y: float, std_y: float) -> float:
    r""":math:`\Pr\{\mu_x / Y \le z\}`, :math:`Y \sim \mathcal N(\mu_y, \sigma_y^2)`,
    :math:`\sigma_y > 0`: the events :math:`\{Y > 0, \mu_x \le zY\}` and
    :math:`\{Y < 0, \mu_x \ge zY\}` written as intervals of :math:`Y` around :math:`t = \mu_x/z`."""

    def below(y: float) -> float:
        return _normal_cdf((y - mean_y) / std_y)

    if mean_x == 0.0:
        return 1.0 if z >= 0.0 else 0.0
    if z == 0.0:  # mu_x / Y <= 0: Y has the sign opposite to mu_x
        return below(0.0) if mean_x > 0.0 else 1.0 - below(0.0)
    t = mean_x / z
    if z > 0.0:
        return (1.0 - below(t)) + below(0.0) if t > 0.0 else (1.0 - below(0.0)) + below(t)
    return below(t) - below(0.0) if t > 0.0 else below(0.0) - below(t)


def ratio_density(
    z: float, mean_x: float, mean_y: float, std_x: float, std_y: float, rho: float = 0.0
) -> float:
    r"""Hinkley's density :math:`f_Z(z)` for :math:`\sigma_x, \sigma_y > 0` (module docstring)."""
    _check(std_x, std_y, rho)
    if std_x == 0.0 or std_y == 0.0:
        raise ValueError("the ratio density needs std_x > 0 and std_y > 0")
    return _density(z, mean_x, mean_y, std_x, std_y, rho)


def _density(
    z: float, mean_x: float, mean_y: float, std_x: float, std_y: float, rho: float
) -> float:
    """:func:`ratio_density` without the argument checks (the per-step path)."""
    q2 = 1.0 - rho * rho
    sxy = std_x * std_y
    a2 = z * z / std_x**2 - 2.0 * rho * z / sxy + 1.0 / std_y**2
    a = math.sqrt(a2)
    b = mean_x * z / std_x**2 - rho * (mean_x + mean_y * z) / sxy + mean_y / std_y**2
    c = mean_x**2 / std_x**2 - 2.0 * rho * mean_x * mean_y / sxy + mean_y**2 / std_y**2
    q = math.sqrt(q2)
    first = (
        b
        * math.exp((b * b - c * a2) / (2.0 * q2 * a2))
        / (_SQRT2PI * sxy * a2 * a)
        * (2.0 * _normal_cdf(b / (q * a)) - 1.0)
    )
    return first + q / (math.pi * sxy * a2) * math.exp(-c / (2.0 * q2))


def interval_probability(
    c: float, mean_x: float, mean_y: float, std_x: float, std_y: float, rho: float = 0.0
) -> float:
    r""":math:`P(c) = \Pr\{|X / Y| \le c\} = F_Z(c) - F_Z(-c)` for :math:`c \ge 0`."""
    if c < 0.0:
        raise ValueError(f"c must be >= 0, got {c}")
    _check(std_x, std_y, rho)
    return _interval(c, mean_x, mean_y, std_x, std_y, rho)


def _interval(
    c: float, mean_x: float, mean_y: float, std_x: float, std_y: float, rho: float
) -> float:
    """:func:`interval_probability` without the argument checks (the per-step path)."""
    if std_y == 0.0 and mean_y == 0.0:
        return 0.0  # Y = 0: no ratio, no finite interval holds it
    if std_x == 0.0 and mean_x == 0.0:
        return 1.0  # Z = 0 almost surely
    upper = _cdf(c, mean_x, mean_y, std_x, std_y, rho)
    if std_x == 0.0 and std_y == 0.0:
        return upper - (1.0 if mean_x / mean_y < -c else 0.0)
    return max(upper - _cdf(-c, mean_x, mean_y, std_x, std_y, rho), 0.0)


@dataclass(frozen=True)
class RatioBound:
    r"""The bound :math:`c` with :math:`\Pr\{|X/Y| \le c\} = p`, or the cap.

    Attributes:
        c: the bound, in :math:`[0, c_0]`.
        attained: ``False`` when :math:`P(c_0) < p` and ``c`` is the cap :math:`c_0`.
        probability: :math:`P(c)` at the returned ``c``.
        steps: Newton/bisection steps taken.
    """

    c: float
    attained: bool
    probability: float
    steps: int


def ratio_bound(
    probability: float,
    mean_x: float,
    mean_y: float,
    std_x: float,
    std_y: float,
    rho: float = 0.0,
    *,
    cap: float = DEFAULT_CAP,
) -> RatioBound:
    r"""The smallest :math:`c \in [0, c_0]` with :math:`\Pr\{|X/Y| \le c\} \ge p` (module docstring).

    Args:
        probability: :math:`p \in (0, 1)` ([5]: :math:`\sqrt{1 - \delta}`).
        mean_x, std_x: the numerator (the commanded-input error: mean 0, std :math:`\sigma`).
        mean_y, std_y: the denominator (:math:`1 + \partial\mu/\partial v` and the std of
            :math:`\partial g/\partial v`).
        rho: their correlation ([5]: 0).
        cap: :math:`c_0 > 0`.

    Example:
        >>> b = ratio_bound(0.95, 0.0, 2.0, 1.0, 0.0)  # Gaussian N(0, 1/4): 1.96 / 2
        >>> round(b.c, 6), b.attained
        (0.979982, True)
    """
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    if not cap > 0.0:
        raise ValueError(f"cap must be > 0, got {cap}")
    _check(std_x, std_y, rho)
    args = (mean_x, mean_y, std_x, std_y, rho)
    if std_x == 0.0:  # P(0) = Pr{Z = 0} > 0 only for a constant numerator
        at_zero = _interval(0.0, *args)
        if at_zero >= probability:
            return RatioBound(0.0, True, at_zero, 0)
    smooth = std_x > 0.0 and std_y > 0.0
    low, high, cap_checked = 0.0, cap, False
    quantile = float(ndtri(0.5 * (1.0 + probability)))
    if mean_y != 0.0:  # Gaussian answer, widened by the denominator's spread at that quantile
        start = quantile * std_x / abs(mean_y) * math.hypot(1.0, quantile * std_y / mean_y)
    else:
        start = cap
    c = min(max(start, 0.0), cap)
    steps = 0
    while steps < _MAX_STEPS and high - low > 4.0 * math.ulp(high):
        steps += 1
        value = _interval(c, *args) - probability
        if abs(value) <= PROBABILITY_TOLERANCE:
            return RatioBound(c, True, value + probability, steps)
        if value > 0.0:
            high = c
        else:
            low = c
        slope = (_density(c, *args) + _density(-c, *args)) if smooth else 0.0
        candidate = c - value / slope if slope > 0.0 else math.nan
        if not cap_checked and high == cap and not candidate < cap:
            # The root is beyond the iterate: P(c0) decides whether it lies inside [0, c0].
            cap_checked = True
            at_cap = _interval(cap, *args)
            if not at_cap >= probability:
                return RatioBound(cap, False, at_cap, steps)
        c = candidate if low < candidate < high else 0.5 * (low + high)
    if not cap_checked and high == cap:
        at_cap = _interval(cap, *args)
        if not at_cap >= probability:
            return RatioBound(cap, False, at_cap, steps)
    return RatioBound(high, True, _interval(high, *args), steps)
