"""Example budgets of the property tests.

CI runs hypothesis derandomised with each test's own budget (``examples(n) == n``); the stress
script (``scripts/stress.sh``) sets ``FLATGP_STRESS_EXAMPLES`` and every property test then runs
at least that many randomised examples.
"""

from __future__ import annotations

import os


def examples(default: int) -> int:
    """The example budget of one property test: ``default``, raised by the stress script."""
    stress = int(os.environ.get("FLATGP_STRESS_EXAMPLES", "0"))
    return max(default, stress)
