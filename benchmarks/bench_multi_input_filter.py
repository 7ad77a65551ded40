r"""Latency and agreement of the multi-input stability filter, p = m = 2.

Run: ``python benchmarks/bench_multi_input_filter.py`` (``--instances 2000``), and
``python benchmarks/bench_multi_input_filter.py --agreement 300`` for the agreement table.

**Latency** (default): random instances of the ``generic`` family (bounded inputs; the CLF
constraint active on some, inactive on others) and of the ``active`` family (a desired flat input
far from the nominal one: the CLF constraint binds, the exact shortcut never applies), each with
0 and with 2 flat-state chance constraints. For every instance both paths solve it in turn
(interleaved, so that a change of load hits them alike; cvxpy's 1-2 ms of Python then evicts
the caches the fast path would keep), then the fast path alone solves the same instances again
(``direct alone``, as a control loop running one controller sees it); BLAS pinned to one thread.
The time is ``MultiInputSolution.solve_time_s`` (the whole decision: validation, data reduction,
solve, slacks). Printed: median and 99th percentile per row and the ratios of the medians, and
as a yardstick of the machine's speed in the same run, today's scalar ``ExactFilter.solve``
(p = m = 1, bounded; ``reference`` row).

**Agreement** (``--agreement N``): ``N`` random instances of every family of
``tests/helpers/multi_input_reference.py`` (degenerate ones included), solved by both paths and by
scipy's L-BFGS-B from 9 starts on the eliminated-slack objective written from the problem
statement; printed per path: instances, fallbacks, the largest objective gap
:math:`(J_{ours} - J_{scipy}) / (1 + |J_{scipy}|)` (negative: ours is better), the largest
projected-gradient (KKT) residual relative to :math:`1 + |J|`, and for p = m = 1 the same gap to
``solve_filter(method="exact")``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the tests' independent reference

from flatgp_torch.control.multi_input_filter import (
    MULTI_INPUT_METHODS,
    MultiInputFilter,
    solve_multi_input_filter,
)
from flatgp_torch.control.socp import ExactFilter, solve_filter
from tests.helpers.multi_input_reference import (
    FAMILIES,
    Instance,
    chance_of,
    kkt_residual,
    objective,
    random_instance,
    reference_minimum,
)


def with_chance(instance: Instance, rng: np.random.Generator) -> Instance:
    """The same instance with the two chance constraints of the ``chance`` family added."""
    donor = random_instance(rng, "chance")
    instance.a_d, instance.b_d, instance.z, instance.chance = (
        donor.a_d, donor.b_d, donor.z, donor.chance,
    )  # fmt: skip
    return instance


def _row(family: str, num_chance: int, path: str, times: list[float], fallbacks: int) -> float:
    median = float(np.median(times))
    p99 = float(np.percentile(times, 99))
    print(f"{family:<10} {num_chance:>2} {path:<16} {median:>8.1f} {p99:>8.1f} {fallbacks:>9}")
    return median


def _scalar_reference(instances: int, rng: np.random.Generator) -> None:
    """The machine's speed in this run: today's scalar exact filter, p = m = 1, bounded."""
    times = []
    for _ in range(instances):
        instance = random_instance(rng, "generic", p=1, m=1)
        solver = ExactFilter(u_min=float(instance.u_min[0]), u_max=float(instance.u_max[0]))
        solution = solver.solve(
            instance.c[0], instance.sigma[0], v_des=float(instance.v_des[0]),
            v_nom=float(instance.v_nom[0]), w=float(instance.w[0]), h=instance.h,
        )  # fmt: skip
        times.append(solution.solve_time_s * 1e6)
    _row("reference", 0, "scalar exact", times, 0)


def latency(instances: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    print(f"load average {os.getloadavg()[0]:.2f}; {instances} instances per row; times in us")
    print(f"{'family':<10} {'J':>2} {'path':<16} {'median':>8} {'p99':>8} {'fallbacks':>9}")
    for family in ("generic", "active"):
        for num_chance in (0, 2):
            problems = []
            for _ in range(instances):
                instance = random_instance(rng, family)
                problems.append(with_chance(instance, rng) if num_chance else instance)
            times = {method: [] for method in (*MULTI_INPUT_METHODS, "direct alone")}
            fallbacks = dict.fromkeys(times, 0)
            passes = [(m, m) for m in MULTI_INPUT_METHODS], [("direct", "direct alone")]
            for interleaved in passes:  # both paths in turn, then the fast path on its own
                for instance in problems:
                    for method, label in interleaved:
                        solver = MultiInputFilter(
                            2, 2, u_min=instance.u_min, u_max=instance.u_max,
                            chance=chance_of(instance), method=method,
                        )  # fmt: skip
                        solution = solver.solve(
                            instance.c, instance.sigma, **instance.kwargs(), z=instance.z
                        )
                        times[label].append(solution.solve_time_s * 1e6)
                        fallbacks[label] += solution.fallback
            medians = {label: _row(family, num_chance, label, times[label], fallbacks[label])
                       for label in times}  # fmt: skip
            if family == "generic" and not num_chance:
                _scalar_reference(instances, rng)
            print(
                f"{'':<13} cvxpy / direct medians: interleaved "
                f"{medians['clarabel'] / medians['direct']:.1f}x, "
                f"vs direct alone {medians['clarabel'] / medians['direct alone']:.1f}x"
            )


def _print_agreement(
    title: str, rows: dict[tuple[str, str], list[tuple[float, float, bool]]]
) -> None:
    print(title)
    header = ("family", "path", "n", "fallbacks", "max gap", "min gap", "KKT med", "KKT max")
    print("{:<11} {:<9} {:>5} {:>9} {:>10} {:>10} {:>10} {:>10}".format(*header))
    for (family, method), entries in rows.items():
        gaps, residuals, fallbacks = (np.array(x) for x in zip(*entries, strict=True))
        print(
            f"{family:<11} {method:<9} {len(gaps):>5} {int(fallbacks.sum()):>9} {gaps.max():>10.2e} "
            f"{gaps.min():>10.2e} {np.median(residuals):>10.2e} {residuals.max():>10.2e}"
        )


def agreement(instances: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    rows: dict[tuple[str, str], list[tuple[float, float, bool]]] = {}
    for family in FAMILIES:
        for _ in range(instances):
            instance = random_instance(rng, family)
            reference, _ = reference_minimum(instance, rng)
            for method in MULTI_INPUT_METHODS:
                solution = solve_multi_input_filter(
                    instance.c, instance.sigma, **instance.kwargs(), u_min=instance.u_min,
                    u_max=instance.u_max, method=method, chance=chance_of(instance), z=instance.z,
                )  # fmt: skip
                value = objective(instance, solution.u)
                gap = (value - reference) / (1.0 + abs(reference))
                residual = kkt_residual(instance, solution.u) / (1.0 + abs(value))
                rows.setdefault((family, method), []).append((gap, residual, solution.fallback))
    _print_agreement("p = m = 2 vs scipy L-BFGS-B (9 starts); gap = (J - J_scipy) / (1 + |J_scipy|), "
                     "KKT = |projected gradient| / (1 + |J|)", rows)  # fmt: skip
    rows = {}
    for family in FAMILIES[:5]:
        for _ in range(instances):
            instance = random_instance(rng, family, p=1, m=1)
            bounds = {"u_min": float(instance.u_min[0]), "u_max": float(instance.u_max[0])}
            scalar = solve_filter(
                instance.c[0], instance.sigma[0], v_des=float(instance.v_des[0]),
                v_nom=float(instance.v_nom[0]), w=float(instance.w[0]), h=instance.h, **bounds,
                method="exact",
            )  # fmt: skip
            exact = objective(instance, np.array([scalar.u]))
            for method in MULTI_INPUT_METHODS:
                ours = solve_multi_input_filter(
                    instance.c[0], instance.sigma[0], **instance.kwargs(), **bounds, method=method
                )
                value = objective(instance, ours.u)
                gap = (value - exact) / (1.0 + abs(exact))
                residual = kkt_residual(instance, ours.u) / (1.0 + abs(value))
                rows.setdefault((family, method), []).append((gap, residual, ours.fallback))
    _print_agreement("p = m = 1 vs solve_filter(method='exact')", rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--instances", type=int, default=2000)
    parser.add_argument("--agreement", type=int, default=0, metavar="N")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    with threadpool_limits(limits=1):
        if args.agreement:
            agreement(args.agreement, args.seed)
        else:
            latency(args.instances, args.seed)


if __name__ == "__main__":
    main()
