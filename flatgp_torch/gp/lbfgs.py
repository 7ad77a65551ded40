r"""L-BFGS for a batch of independent problems: one memory, one line search, one stop per member.

Member :math:`b` minimises its own :math:`f_b(x_b)`; the batch is evaluated together (one
batched Cholesky for GP restarts), but nothing couples the members: member :math:`b` follows
exactly the iterates it would follow alone. Per member, step :math:`k`:

* direction :math:`d_k = -H_k g_k` by the two-loop recursion over the last
  :data:`HISTORY_SIZE` pairs :math:`(s_i, y_i)`, :math:`H_k^0 = \frac{s^\top y}{y^\top y} I` of
  the newest pair (Nocedal & Wright, Algorithm 7.4); no pair yet: :math:`d_0 = -g_0`. A
  direction that is not a descent direction (:math:`g^\top d \ge 0`) drops the memory and
  restarts from :math:`-g_k`;
* backtracking line search from :math:`t = \mathrm{lr}` (the first step from
  :math:`t = \mathrm{lr}\,\min(1, 1/\lVert g_0\rVert_1)`, as ``torch.optim.LBFGS``): the trial
  point :math:`x_k + t d_k` is accepted when its loss and gradient are finite and the Armijo
  condition :math:`f(x_k + t d_k) \le f_k + c_1 t\, g_k^\top d_k` (:math:`c_1 = 10^{-4}`) holds;
  otherwise :math:`t` becomes the minimiser of the quadratic through :math:`f_k`,
  :math:`g_k^\top d_k` and the trial loss, kept within :math:`[0.1 t, 0.5 t]` (halved if the
  trial is not finite). A member whose search fails :data:`MAX_EVALUATIONS` times stops at
  :math:`x_k`;
* the pair :math:`s = t d_k`, :math:`y = g_{k+1} - g_k` enters the memory only if
  :math:`s^\top y > \epsilon\, y^\top y` (curvature; :math:`\epsilon` = machine epsilon),
  which keeps :math:`H_k` positive definite without a Wolfe curvature condition;
* convergence: the member stops after the step when
  :math:`|f_k - f_{k+1}| \le \tau \max(1, |f_k|, |f_{k+1}|)` (``tolerance``) or
  :math:`\lVert g_{k+1}\rVert_\infty \le` :data:`GRADIENT_TOLERANCE`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch

__all__ = [
    "GRADIENT_TOLERANCE",
    "HISTORY_SIZE",
    "LBFGS_TOLERANCE",
    "MAX_EVALUATIONS",
    "LbfgsResult",
    "minimise",
]

#: Default ``tolerance`` of the stopping rule (loss change per step, relative to max(1, |f|)).
LBFGS_TOLERANCE = 1e-9
HISTORY_SIZE = 100
MAX_EVALUATIONS = 25
GRADIENT_TOLERANCE = 1e-9
_ARMIJO = 1e-4

#: ``evaluate(x, members)``: losses ``(b,)`` and gradients ``(b, P)`` of the members
#: ``members`` (indices into the batch) at their points ``x`` ``(b, P)``; a non-finite loss or
#: gradient marks a point that cannot be evaluated.
Evaluate = Callable[[torch.Tensor, tuple[int, ...]], tuple[torch.Tensor, torch.Tensor]]


@dataclass
class _Member:
    """The state of one member: its point, loss, gradient and curvature pairs."""

    x: torch.Tensor
    f: float
    g: torch.Tensor
    pairs: list[tuple[torch.Tensor, torch.Tensor]] = field(default_factory=list)
    steps: int = 0
    history: list[float] = field(default_factory=list)
    stopped: str = ""

    def direction(self) -> torch.Tensor:
        """The two-loop recursion :math:`-H g` (steepest descent without pairs)."""
        q = -self.g
        alphas = []
        for s, y in reversed(self.pairs):
            alpha = torch.dot(s, q) / torch.dot(y, s)
            q = q - alpha * y
            alphas.append(alpha)
        if self.pairs:
            s, y = self.pairs[-1]
            q = q * (torch.dot(s, y) / torch.dot(y, y))
        for (s, y), alpha in zip(self.pairs, reversed(alphas), strict=True):
            beta = torch.dot(y, q) / torch.dot(y, s)
            q = q + (alpha - beta) * s
        return q


@dataclass(frozen=True)
class LbfgsResult:
    """What :func:`minimise` did, per member.

    :ivar x: ``(B, P)`` final points.
    :ivar loss: ``(B,)`` losses at ``x``.
    :ivar history: per member, its loss before each of its steps.
    :ivar steps: accepted steps per member.
    :ivar stopped: why each member stopped: ``"converged"``, ``"line search"`` (no acceptable
        point within :data:`MAX_EVALUATIONS` trials), or ``"iterations"``.
    :ivar evaluations: batched evaluations.
    """

    x: torch.Tensor
    loss: torch.Tensor
    history: tuple[tuple[float, ...], ...]
    steps: tuple[int, ...]
    stopped: tuple[str, ...]
    evaluations: int


def _finite(f: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    return torch.isfinite(f) & torch.isfinite(g).all(dim=-1)


def minimise(
    evaluate: Evaluate,
    x0: torch.Tensor,
    *,
    iterations: int,
    lr: float,
    tolerance: float,
    on_step: Callable[[int], None] | None = None,
) -> LbfgsResult:
    r"""Minimise every member of ``x0`` ``(B, P)`` for at most ``iterations`` steps each.

    ``on_step(k)`` is called after the batch's ``k``-th iteration (every active member took
    one step or stopped). A non-finite loss or gradient at ``x0`` raises ``ValueError``.
    """
    active = tuple(range(x0.shape[0]))
    f0, g0 = evaluate(x0, active)
    evaluations = 1
    if not bool(_finite(f0, g0).all()):
        raise ValueError(f"the loss is not finite at the initial point (losses {f0.tolist()})")
    members = [_Member(x0[b].clone(), float(f0[b]), g0[b].clone()) for b in active]
    for iteration in range(iterations):
        active = tuple(b for b, member in enumerate(members) if not member.stopped)
        if not active:
            break
        directions, slopes, steps = {}, {}, {}
        for b in active:
            member = members[b]
            d = member.direction()
            slope = float(torch.dot(member.g, d))
            if not slope < 0.0:
                member.pairs.clear()
                d = -member.g
                slope = float(torch.dot(member.g, d))
            directions[b], slopes[b] = d, slope
            first = member.steps == 0
            steps[b] = lr * min(1.0, 1.0 / float(member.g.abs().sum())) if first else lr
            member.history.append(member.f)
        searching = list(active)
        for _ in range(MAX_EVALUATIONS):
            if not searching:
                break
            trial = torch.stack([members[b].x + steps[b] * directions[b] for b in searching])
            f, g = evaluate(trial, tuple(searching))
            evaluations += 1
            finite = _finite(f, g)
            still = []
            for i, b in enumerate(searching):
                member, t, slope = members[b], steps[b], slopes[b]
                f_trial = float(f[i])
                if bool(finite[i]) and f_trial <= member.f + _ARMIJO * t * slope:
                    _accept(member, trial[i], f_trial, g[i], tolerance)
                    continue
                if bool(finite[i]):
                    curvature = f_trial - member.f - slope * t
                    shrink = -slope * t / (2.0 * curvature) if curvature > 0.0 else 0.5
                    steps[b] = t * min(max(shrink, 0.1), 0.5)
                else:
                    steps[b] = 0.5 * t
                still.append(b)
            searching = still
        for b in searching:
            members[b].history.pop()
            members[b].stopped = "line search"
        if on_step is not None:
            on_step(iteration + 1)
    for member in members:
        member.stopped = member.stopped or "iterations"
    return LbfgsResult(
        x=torch.stack([member.x for member in members]),
        loss=torch.tensor([member.f for member in members], dtype=x0.dtype),
        history=tuple(tuple(member.history) for member in members),
        steps=tuple(member.steps for member in members),
        stopped=tuple(member.stopped for member in members),
        evaluations=evaluations,
    )


def _accept(member: _Member, x: torch.Tensor, f: float, g: torch.Tensor, tolerance: float) -> None:
    """Move ``member`` to the accepted point; update its memory; stop it if it converged."""
    s, y = x - member.x, g - member.g
    if float(torch.dot(s, y)) > torch.finfo(x.dtype).eps * float(torch.dot(y, y)):
        member.pairs.append((s, y))
        del member.pairs[:-HISTORY_SIZE]
    previous = member.f
    member.x, member.f, member.g = x.clone(), f, g.clone()
    member.steps += 1
    scale = max(1.0, abs(previous), abs(f))
    if abs(previous - f) <= tolerance * scale or float(g.abs().max()) <= GRADIENT_TOLERANCE:
        member.stopped = "converged"
