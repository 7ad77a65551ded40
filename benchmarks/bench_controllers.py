r"""Per-step decision latency of every controller with a real exported GP posterior.

For each training-set size N two :class:`flatgp_torch.ControlAffineGP` are fitted (briefly) to
synthetic 1-D quadrotor data in a *child* process, one with the nominal model's prior mean
``AffineMean.from_system(nominal)`` (the production configuration, ``nominal_mean: true``:
the loaded posterior rebuilds it with ``make_system`` and evaluates the nominal
``alpha``/``beta`` at every query) and one with a zero mean. Both are exported with
:func:`flatgp_torch.export_posterior` and loaded here with :func:`flatgp_torch.load_posterior`,
so that this process never imports torch (the numpy-only runtime, as in a control loop).

Measured, with BLAS pinned to one thread (threadpoolctl), on flat states around a reference:

* the decision time ``solve_time_s`` of every controller (error, outer loop, posterior query
  ``affine_form``, solve) with the nominal-mean posterior; the robust LQR of [5] (``robust_lqr``)
  reads an inverse GP fitted to the same data (GP mean, its ``v``-derivative and the
  ratio-of-Gaussians bound per step), ``robust_lqr_exact`` the forward posterior;
* the posterior query alone, with the nominal and with the zero prior mean (their difference
  is the cost of the nominal model's flat maps per query), and the filter solve alone (the pre-validated
  :class:`~flatgp_torch.control.exact_filter.ExactFilter` vs. the persistent cvxpy/Clarabel
  :class:`~flatgp_torch.control.SocpFilter`) on the same problems: the closed-loop problems
  (``v_des = v_nom``: the CLF constraint is rarely active) and the same problems with ``v_des``
  pushed by 3 along ``sign(w)``, so that the closed form violates the CLF condition and the
  filter has to act ("CLF pushed").

Each of these calls runs over the same states in two schedules. **Control loop**: each call
takes ``--block`` consecutive states in a row, as a control loop running one controller does
(its posterior and code stay in cache between steps), the order of the calls shuffled in every
round so that load on the shared machine hits all of them alike. **Interleaved**: every call
at every state, in a shuffled order (rounds of one state), so that the cvxpy solves of the
others evict the posterior's :math:`L^{-1}` (0.5 MB at N = 250) and the interpreter's working
set from the cache before each call: a cache-cold worst case.

Reports medians, p99, the ratio of each median to ``socp/exact`` of the same run and schedule,
the speed-up of the exact solve over cvxpy/Clarabel, and the issue-4 targets.

Usage::

    python benchmarks/bench_controllers.py [--sizes 250 1000] [--steps 2000] [--block 50]
        [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from flatgp_torch import AffinePosterior, load_posterior
from flatgp_torch.control import Controller, SocpFilter, lqr_clf, make_controller
from flatgp_torch.control.exact_filter import ExactFilter
from flatgp_torch.pipelines.run_posteriors import load_inverse_posterior
from flatgp_torch.references import Sinusoid
from flatgp_torch.systems import make_system

INPUT_BOUNDS = (-15.0, 15.0)
CONTROLLERS = [
    ("nominal_lqr", {}),
    ("closed_form", {}),
    ("constrained_qp/exact", {"method": "exact"}),
    ("constrained_qp/clarabel", {"method": "clarabel"}),
    ("socp/exact", {"method": "exact"}),
    ("socp/clarabel", {"method": "clarabel"}),
    ("robust_lqr", {}),
    ("robust_lqr_exact", {}),
]
REFERENCE = Sinusoid(amplitude=0.5, omega=0.7)
PUSH = 3.0  # v_des - v_nom along sign(w) of the "CLF pushed" solve problems
SOLVES = {"exact": ExactFilter, "cvxpy/clarabel": SocpFilter}
TARGETS_US = {"socp/exact": (250, 60.0), "socp/clarabel": (250, 1500.0)}
TARGET_SPEEDUP = 50.0


PRIOR_MEANS = ("nominal", "zero")


def build_posterior(num_train: int, prior_mean: str, path: str, seed: int) -> None:
    """Fit a control-affine GP to noisy quadrotor flat inputs and export it (runs in a child).

    ``prior_mean`` is ``"nominal"`` (``AffineMean.from_system(nominal)``) or ``"zero"``.
    """
    import torch

    from flatgp_torch import AffineMean, ControlAffineGP, export_posterior, fit_gp

    torch.set_num_threads(1)
    rng = np.random.default_rng(seed)
    plant = make_system("quadrotor_1d")
    times = rng.uniform(0.0, 20.0, size=num_train)
    z = REFERENCE.flat(times, 3)[0] + rng.normal(0.0, [0.2, 0.2, 0.5], size=(num_train, 3))
    u = rng.uniform(-0.5, 0.5, size=num_train)
    v = plant.flat_input(z, u) + rng.normal(0.0, 0.05, size=num_train)
    nominal = make_system("quadrotor_1d", variant="nominal")
    mean = AffineMean.from_system(nominal) if prior_mean == "nominal" else None
    model = ControlAffineGP(np.column_stack([z, u]), v, mean_module=mean).double()
    model, _ = fit_gp(model, iterations=30, lr=0.1, progress=False)
    metadata = {"benchmark": "bench_controllers", "N": num_train, "prior_mean": prior_mean}
    export_posterior(model, path, metadata=metadata)


def build_inverse_posterior(num_train: int, path: str, seed: int) -> None:
    r"""Fit the inverse GP of [5] to the same data as :func:`build_posterior` (inputs
    :math:`(z, v)`, targets :math:`\hat\psi(z, u) - v`) and write it (runs in a child)."""
    import torch

    from flatgp_torch import fit_gp
    from flatgp_torch.gp.inverse_model import (
        InverseGP,
        inverse_posterior_arrays,
        inverse_training_set,
    )
    from flatgp_torch.gp.inverse_posterior_file import write_inverse_posterior_file

    torch.set_num_threads(1)
    rng = np.random.default_rng(seed)
    plant = make_system("quadrotor_1d")
    nominal = make_system("quadrotor_1d", variant="nominal")
    times = rng.uniform(0.0, 20.0, size=num_train)
    z = REFERENCE.flat(times, 3)[0] + rng.normal(0.0, [0.2, 0.2, 0.5], size=(num_train, 3))
    u = rng.uniform(-0.5, 0.5, size=num_train)
    v = plant.flat_input(z, u) + rng.normal(0.0, 0.05, size=num_train)
    inputs, targets = inverse_training_set(z, u, v, nominal)
    model = InverseGP(torch.from_numpy(inputs), torch.from_numpy(targets)).double()
    fit_gp(model, iterations=30, lr=0.1, progress=False)
    write_inverse_posterior_file(path, inverse_posterior_arrays(model), {"N": num_train})


def _states(count: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    times = rng.uniform(0.0, 20.0, size=count)
    return times, REFERENCE.flat(times, 3)[0] + rng.normal(0.0, [0.1, 0.1, 0.3], size=(count, 3))


def _summary(samples_s: list[float]) -> tuple[float, float]:
    samples_us = 1e6 * np.asarray(samples_s)
    return float(np.median(samples_us)), float(np.percentile(samples_us, 99))


def _time_call(function, *args) -> float:
    start = time.perf_counter()
    function(*args)
    return time.perf_counter() - start


def _latencies(
    calls: dict[str, Callable[[int], float]], count: int, block: int, rng: np.random.Generator
) -> dict[str, tuple[float, float]]:
    """Median and p99 [us] of the seconds ``call(i)`` reports for the items ``i < count``.

    The items are cut into rounds of ``block``; in every round the calls take their turn in a
    new random order, each running the round's items one after the other.
    """
    samples: dict[str, list[float]] = {label: [] for label in calls}
    order = list(calls)
    for start in range(0, count, block):
        rng.shuffle(order)
        for label in order:
            call = calls[label]
            samples[label].extend(call(i) for i in range(start, min(start + block, count)))
    return {label: _summary(values) for label, values in samples.items()}


def _decision_time(
    controller: Controller, times: np.ndarray, states: np.ndarray
) -> Callable[[int], float]:
    return lambda i: controller.compute(times[i], states[i], REFERENCE)[1]["solve_time_s"]


def _query_time(posterior: AffinePosterior, states: np.ndarray) -> Callable[[int], float]:
    return lambda i: _time_call(posterior.affine_form, states[i])


def _solve_time(solver: ExactFilter | SocpFilter, problems: list[tuple]) -> Callable[[int], float]:
    def timed(i: int) -> float:
        c, sigma, data = problems[i]
        start = time.perf_counter()
        solver.solve(c, sigma, **data)
        return time.perf_counter() - start

    return timed


def benchmark_size(
    paths: dict[str, Path], inverse_path: Path, steps: int, block: int, seed: int
) -> dict[str, dict[str, tuple[float, float]]]:
    """Median and p99 latency [us] of each controller and of the isolated queries and solves.

    ``paths`` maps each of :data:`PRIOR_MEANS` to an exported posterior; the controllers use
    the nominal-mean one, ``robust_lqr`` the inverse GP at ``inverse_path``. Returns ``{schedule: {label: (median, p99)}}`` for the schedules
    ``"control loop"`` (``block`` consecutive states per turn) and ``"interleaved"`` (one).
    """
    posteriors = {mean: load_posterior(path) for mean, path in paths.items()}
    posterior = posteriors["nominal"]
    inverse, _ = load_inverse_posterior(inverse_path)
    clf = lqr_clf(3, Q=[20.0, 15.0, 5.0], R=0.1)
    nominal = make_system("quadrotor_1d", variant="nominal")
    controllers = {
        label: make_controller(
            label.split("/")[0],
            clf=clf,
            nominal=nominal,
            posterior=inverse if label == "robust_lqr" else posterior,
            input_bounds=INPUT_BOUNDS,
            **params,
        )
        for label, params in CONTROLLERS
    }
    solvers = {
        name: cls(u_min=INPUT_BOUNDS[0], u_max=INPUT_BOUNDS[1]) for name, cls in SOLVES.items()
    }
    rng = np.random.default_rng(seed)
    times, states = _states(steps, rng)
    problems: dict[str, list[tuple]] = {"closed loop": [], "CLF pushed": []}
    for t, z in zip(times, states, strict=True):
        c, sigma = posterior.affine_form(z)
        z_ref, v_ref = REFERENCE.flat(t, 3)
        _, v_nom, w, h = clf.terms(z - z_ref, v_ref)
        for kind, v_des in (("closed loop", v_nom), ("CLF pushed", v_nom + PUSH * np.sign(w))):
            problems[kind].append((c, sigma, {"v_des": v_des, "v_nom": v_nom, "w": w, "h": h}))
    calls = {label: _decision_time(ctrl, times, states) for label, ctrl in controllers.items()}
    for mean, queried in posteriors.items():
        calls[f"query: affine_form ({mean} mean)"] = _query_time(queried, states)
    for kind, instances in problems.items():
        for name, solver in solvers.items():
            calls[f"solve ({kind}): {name}"] = _solve_time(solver, instances)
    results = {
        schedule: _latencies(calls, steps, size, rng)
        for schedule, size in (("control loop", block), ("interleaved", 1))
    }
    fallbacks = {label: ctrl.fallback_count for label, ctrl in controllers.items()}
    if any(fallbacks.values()):
        print(f"fallbacks: {fallbacks}")
    active = {
        kind: sum(solvers["exact"].solve(c, sigma, **data).d > 0.0 for c, sigma, data in instances)
        for kind, instances in problems.items()
    }
    print(
        f"{paths['nominal'].name}: CLF slack > 0 (exact) on {active['closed loop']}/{steps} closed-loop "
        f"and {active['CLF pushed']}/{steps} pushed problems"
    )
    return results


Results = dict[int, dict[str, dict[str, tuple[float, float]]]]
"""``{N: {schedule: {label: (median us, p99 us)}}}``."""


def _table(results: Results) -> str:
    sizes = sorted(results)
    header = "| path | " + " | ".join(
        f"N={n} {schedule}: median us | p99 us | / socp/exact"
        for n in sizes
        for schedule in ("control loop", "interleaved")
    )
    lines = [header + " |", "|---|" + "---:|---:|---:|" * 2 * len(sizes)]
    for label in results[sizes[0]]["control loop"]:
        cells = []
        for n in sizes:
            for schedule in ("control loop", "interleaved"):
                measured = results[n][schedule]
                median, p99 = measured[label]
                cells.append(f"{median:.1f} | {p99:.1f} | {median / measured['socp/exact'][0]:.2f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _verdict(results: Results) -> str:
    """The solve speed-ups and the issue-4 targets, from the medians of this run."""
    lines = []
    for n in sorted(results):
        for schedule, measured in results[n].items():
            for problems in ("closed loop", "CLF pushed"):
                exact = measured[f"solve ({problems}): exact"][0]
                clarabel = measured[f"solve ({problems}): cvxpy/clarabel"][0]
                lines.append(
                    f"N={n}, {problems} ({schedule}): exact solve {exact:.1f} us, cvxpy/Clarabel"
                    f" {clarabel:.1f} us: {clarabel / exact:.0f}x (target >= {TARGET_SPEEDUP:.0f}x)"
                )
    for label, (n, target) in TARGETS_US.items():
        if n in results:
            for schedule, measured in results[n].items():
                median = measured[label][0]
                verdict = "met" if median <= target else "NOT met"
                lines.append(
                    f"N={n}, {label} ({schedule}): median {median:.1f} us "
                    f"(target <= {target:.0f} us: {verdict})"
                )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[250, 1000])
    parser.add_argument("--steps", type=int, default=2000, help="flat states per size")
    parser.add_argument(
        "--block", type=int, default=50, help="consecutive states per controller turn"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args()
    results: Results = {}
    spawn = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory() as directory:
        for num_train in args.sizes:
            paths = {}
            for mean in PRIOR_MEANS:
                paths[mean] = Path(directory) / f"posterior_{num_train}_{mean}.safetensors"
                child = spawn.Process(
                    target=build_posterior, args=(num_train, mean, str(paths[mean]), args.seed)
                )
                child.start()
                child.join()
                if child.exitcode != 0:
                    raise SystemExit(f"building the N={num_train} {mean}-mean posterior failed")
            inverse_path = Path(directory) / f"inverse_{num_train}.safetensors"
            child = spawn.Process(
                target=build_inverse_posterior, args=(num_train, str(inverse_path), args.seed)
            )
            child.start()
            child.join()
            if child.exitcode != 0:
                raise SystemExit(f"building the N={num_train} inverse GP failed")
            with threadpool_limits(limits=1):
                results[num_train] = benchmark_size(
                    paths, inverse_path, args.steps, args.block, args.seed
                )
    print(_table(results))
    print(_verdict(results))
    if args.json is not None:
        args.json.write_text(json.dumps({str(n): r for n, r in results.items()}, indent=2))


if __name__ == "__main__":
    main()
