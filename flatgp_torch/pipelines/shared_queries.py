r"""One batched posterior query per control step for the rollouts of a batch.

The rollouts of a batch (:class:`~flatgp_torch.pipelines.rollout_tasks.ControllerBank`) step in
lockstep, and at every step each GP controller asks the same posterior for the affine form
:math:`(c, \Sigma)` at its own estimated state. One query costs one kernel vector and one
triangular product of :math:`L^{-1}` (about 65 us at N = 250, most of it per-call overhead);
:math:`B` states at once cost one matrix product, about 15 us per state for :math:`B = 40`.

:class:`SharedQueries` answers a batch's queries with one ``posterior.affine_form(Z)`` of shape
``(B, n)`` per step: the bank calls :meth:`SharedQueries.prepare` with the step's estimated
states, and the controller of rollout ``i`` holds ``shared.row(i)``, a posterior whose
``affine_form(z)`` returns row ``i`` of that batch when ``z`` is the state the bank gave for
``i``, and queries the posterior itself otherwise (another state, a step the bank did not
prepare). Either way the controller gets the posterior's affine form at ``z``; the batched
product sums in another order than the single query, so the two agree to rounding (tested to
:math:`10^{-12}` in :math:`c` and :math:`10^{-9}` in :math:`\Sigma`, relative). A step batches
the rows that queried at the step before (every row, at the first step), so a controller that
never queries (the nominal LQR) costs one row of the first step's batch only, and a row whose
state is not finite (its controller does not decide) is left out.

A controller's decision time then no longer contains its query, only a share of the batch's,
so it is not one controller's latency: the rollouts that are not timed share queries
(``evaluation.timed_rollouts``, :func:`~flatgp_torch.pipelines.rollout_tasks.run_batch`) and
record no decision time.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from flatgp_torch.control.affine_form import AffineForm
from flatgp_torch.control.controller_base import Posterior

__all__ = ["SharedQueries", "SharedRow"]


class SharedQueries:
    """The batched affine forms of one posterior at the states of one step (module docstring)."""

    def __init__(self, posterior: Posterior) -> None:
        self.posterior = posterior
        self._members: list[int] = []
        self._wanted: set[int] | None = None  # None: every member, at the first step
        self._prepared: dict[int, tuple[list[float], AffineForm]] = {}

    def row(self, index: int) -> SharedRow:
        """The posterior as rollout ``index`` of the bank's batch sees it."""
        self._members.append(index)
        return SharedRow(self, index)

    @property
    def has_members(self) -> bool:
        """Whether any rollout reads the posterior through :meth:`row`."""
        return bool(self._members)

    def reset(self) -> None:
        """Forget the prepared step and batch every member at the next one (a new rollout)."""
        self._wanted = None
        self._prepared = {}

    def prepare(self, z_hat: np.ndarray) -> None:
        """Query the posterior once for the rows of ``z_hat`` ``(B, n)`` (the bank's states)
        whose controllers queried at the last step."""
        wanted = self._members if self._wanted is None else sorted(self._wanted)
        self._wanted, self._prepared = set(), {}
        if not wanted:
            return
        states = np.asarray(z_hat, dtype=np.float64)[wanted]
        finite = np.isfinite(states).all(axis=1)
        wanted = [index for index, ok in zip(wanted, finite.tolist(), strict=True) if ok]
        if not wanted:
            return
        states = states[finite]
        c, sigma = self.posterior.affine_form(states)
        for position, (index, state) in enumerate(zip(wanted, states.tolist(), strict=True)):
            self._prepared[index] = (state, AffineForm(c[position], sigma[position]))

    def query(self, index: int, z: Any) -> Any:
        """The affine form at ``z`` for rollout ``index``: its prepared row when ``z`` is the
        state it was prepared at, else the posterior's own answer."""
        if self._wanted is not None:  # None: no step prepared since the last reset
            self._wanted.add(index)
        prepared = self._prepared.get(index)
        if prepared is not None and prepared[0] == np.asarray(z, dtype=np.float64).tolist():
            return prepared[1]
        return self.posterior.affine_form(z)


class SharedRow:
    """One rollout's view of a :class:`SharedQueries`: a posterior with ``affine_form(z)``."""

    def __init__(self, shared: SharedQueries, index: int) -> None:
        self._shared = shared
        self._index = index
        posterior = shared.posterior
        self.num_inputs = int(getattr(posterior, "num_inputs", 1))
        self.num_outputs = int(getattr(posterior, "num_outputs", 1))

    def affine_form(self, z: Any) -> Any:
        return self._shared.query(self._index, z)
