r"""The whole per-step decision of the multi-input filter: posterior query of both outputs + filter.

Run: ``python benchmarks/bench_multi_input_decision.py`` (``--steps 3000 --num-train 250``;
``--cvxpygen DIR`` adds a cvxpygen build of the filter, see :func:`cvxpygen_problem`).

The posterior: one control-affine GP per flat output of the planar quadrotor (p = m = 2, flat
state n = 6), ``N`` training points per output, built in numpy from random hyperparameters
(lengthscales, output scales, noise) on a planar-quadrotor data set: plant states around hover
mapped to flat states, random inputs, targets the true plant's flat input plus noise. The
queries are held-out flat states of the same distribution; the rest of each step's data
(``v_des``, ``v_nom``, ``w``, ``h``, bounds) comes from the ``generic`` (the CLF condition
active on some steps) or ``active`` (always active: the exact shortcut never applies) family of
``tests/helpers/multi_input_reference.py``. BLAS pinned to one thread.

Timed per step, wall clock (``perf_counter``) around the whole decision, the paths interleaved
so that a change of load hits them alike:

* ``direct``: ``MultiOutputPosterior.affine_form(z)`` + ``MultiInputFilter.solve_form`` (the
  fast path), and ``direct, solve``: the same with the validating ``solve``;
* ``clarabel``: the same query + the cvxpy reference (``method="clarabel"``, ``solve_form``);
* ``cvxpygen`` (optional): the same query and data reduction, the problem solved by the
  generated code;
* ``query alone``, ``direct filter``, ``clarabel filter`` (and ``cvxpygen filter``): the two
  parts of a decision on their own (the filters' ``solve_form`` on the step's affine form,
  computed untimed);
* ``scalar exact``: the yardstick of this machine's speed in the same run, today's SISO step
  (``AffinePosterior.affine_form`` of one output, m = 1, same N, + ``ExactFilter.solve_form``),
  and ``scalar query``: its ``affine_form`` alone.

Printed: median and 99th percentile per path and the ratios of the medians to the yardstick.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the tests' instance families

from flatgp_torch.control.filter_base import (
    FALLBACK_NONFINITE_SOLUTION,
    STATUS_INACCURATE,
    STATUS_OPTIMAL,
)
from flatgp_torch.control.multi_input_filter import MultiInputFilter
from flatgp_torch.control.multi_input_problem import FilterData
from flatgp_torch.control.socp import ExactFilter
from flatgp_torch.gp.multi_output_posterior import MultiOutputPosterior
from flatgp_torch.gp.np_kernels import StationaryKernel
from flatgp_torch.gp.posterior import AffinePosterior
from flatgp_torch.systems import make_system
from tests.helpers.multi_input_reference import random_instance

STATE_DIM, NUM_INPUTS = 6, 2


def planar_data(num: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat states ``z (num, 6)``, inputs ``u (num, 2)`` and flat inputs ``v (num, 2)`` of the plant."""
    plant = make_system("planar_quadrotor")
    states = np.column_stack([
        rng.uniform(-2, 2, num), rng.uniform(-1.5, 1.5, num), rng.uniform(-2, 2, num),
        rng.uniform(-1.5, 1.5, num), rng.uniform(-0.4, 0.4, num), rng.uniform(7.0, 13.0, num),
    ])  # fmt: skip
    z = np.asarray(plant.state_to_flat(states))
    u = np.column_stack([rng.uniform(-5, 5, num), rng.uniform(-0.5, 0.5, num)])
    return z, u, np.asarray(plant.flat_input(z, u))


def random_posterior(
    z: np.ndarray, u: np.ndarray, y: np.ndarray, rng: np.random.Generator, num_inputs: int
) -> AffinePosterior:
    r"""The exact posterior of a control-affine GP with random RBF hyperparameters on ``(z, u, y)``.

    :math:`K = K_\alpha + \sum_j \mathrm{diag}(u_j) K_{\beta_j} \mathrm{diag}(u_j)`,
    :math:`L L^\top = K + \sigma^2 I`, :math:`a = (K + \sigma^2 I)^{-1} y` (zero prior mean).
    """
    scale = z.std(axis=0)

    def kernel() -> StationaryKernel:
        lengthscale = scale * rng.uniform(0.5, 2.0, size=scale.size)
        return StationaryKernel("rbf", lengthscale, float(rng.uniform(0.5, 2.0)), None)

    alpha, betas = kernel(), [kernel() for _ in range(num_inputs)]
    gram = alpha.gram(z, z)
    for j, beta in enumerate(betas):
        gram += u[:, j, None] * beta.gram(z, z) * u[None, :, j]
    gram[np.diag_indices_from(gram)] += float(rng.uniform(1e-3, 1e-2)) * y.var()
    factor = np.linalg.cholesky(gram)
    return AffinePosterior(
        train_inputs=np.column_stack([z, u]), weights=np.linalg.solve(gram, y),
        cholesky_factor=factor, alpha_kernel=alpha, beta_kernels=betas, num_inputs=num_inputs,
    )  # fmt: skip


CVXPYGEN_STATUSES = {
    "QOCOGEN": {1: STATUS_OPTIMAL, 2: STATUS_INACCURATE},  # QOCO_CUSTOM_SOLVED, _INACCURATE
    "CLARABEL": {1: STATUS_OPTIMAL, 4: STATUS_INACCURATE},  # ClarabelSolved, ClarabelAlmostSolved
}
"""The integer statuses of a generated solver that count as solved, by solver (``cpg_solver.py``)."""


def cvxpygen_problem(directory: Path) -> Any:
    """A ``run``-compatible problem solving with the cvxpygen module built in ``directory``.

    ``directory`` holds ``cpg_module`` generated by ``cvxpygen.cpg.generate_code`` from
    ``CvxpyFilterProblem((2, 2, 1, (True, True), (True, True))).problem``
    (``benchmarks/generate_cvxpygen_filter.py``; a solver of :data:`CVXPYGEN_STATUSES`); its
    parameters are set directly, without cvxpy. The solver's own default settings are loaded once,
    not verbose (the generated workspace starts with every setting zero, ``max_iters`` included,
    until ``set_solver_default_settings`` is called, which cvxpygen's ``cpg_solve`` does per solve); the
    filter's Clarabel settings (the retry's ``equilibrate_enable=False``) do not apply to it and
    are ignored. A status other than solved or solved-inaccurate is a fallback.
    """
    sys.path.insert(0, str(directory.parent))
    module = importlib.import_module(f"{directory.name}.cpg_module")
    prefix = next(name[: -len("cpg_params")] for name in dir(module) if name.endswith("cpg_params"))
    found = re.search(
        r"from_dict\(results_dict, '(\w+)'\)", (directory / "cpg_solver.py").read_text()
    )
    solver = found.group(1).upper() if found else "?"
    if solver not in CVXPYGEN_STATUSES:
        raise ValueError(
            f"{directory}: generated for solver {solver}, expected one of {list(CVXPYGEN_STATUSES)}"
        )
    solved = CVXPYGEN_STATUSES[solver]
    module.set_solver_default_settings()
    module.set_solver_verbose(0)  # cvxpygen's Clarabel default is verbose
    solve = module.solve
    updated = getattr(module, f"{prefix}cpg_updated")()
    for name in ("weights", "cost_factor", "factor_0", "linear", "u_min", "u_max"):
        setattr(updated, name, True)
    parameters = getattr(module, f"{prefix}cpg_params")()

    class CvxpygenProblem:
        def run(
            self, data: FilterData, u_min: np.ndarray, u_max: np.ndarray, settings: Any
        ) -> tuple[np.ndarray | None, str]:
            linear, factors, weights = data.scaled_rows()
            # as cvxpygen's own cpg_solve: matrices column-major, a size-1 parameter a float
            parameters.weights = float(weights[0])
            parameters.cost_factor = data.cost_factor().ravel(order="F").tolist()
            parameters.factor_0 = factors[0].ravel(order="F").tolist()
            parameters.linear = linear.ravel(order="F").tolist()
            parameters.u_min = u_min.tolist()
            parameters.u_max = u_max.tolist()
            result = solve(updated, parameters)
            status = solved.get(result.cpg_info.status)
            if status is None:
                return None, f"fallback:{solver.lower()}_status_{result.cpg_info.status}"
            u = np.array(result.cpg_prim.u)
            return (u, status) if np.isfinite(u).all() else (None, FALLBACK_NONFINITE_SOLUTION)

    problem = CvxpygenProblem()
    problem.solver = solver
    return problem


def timed_step(
    name: str,
    data: Any,
    query: np.ndarray,
    form: tuple[np.ndarray, np.ndarray],
    multi: MultiOutputPosterior,
    single: AffinePosterior,
    solver: MultiInputFilter | None,
    scalar: ExactFilter,
) -> tuple[float, bool]:
    """Wall time and fallback of one decision of path ``name`` at flat state ``query``
    (``form``: the posterior's affine form there, for the filters alone)."""
    start = time.perf_counter()
    if name.startswith("scalar"):
        single_form = single.affine_form(query).single_input()
        if name == "scalar query":
            return time.perf_counter() - start, False
        solution = scalar.solve_form(
            single_form, v_des=float(data.v_des[0]), v_nom=float(data.v_nom[0]),
            w=float(data.w[0]), h=data.h,
        )  # fmt: skip
        return time.perf_counter() - start, bool(solution.fallback)
    c, sigma = form if name.endswith("filter") else multi.affine_form(query)
    if solver is None:  # "query alone"
        return time.perf_counter() - start, False
    solve = solver.solve if name.endswith("solve") else solver.solve_form
    solution = solve(c, sigma, v_des=data.v_des, v_nom=data.v_nom, w=data.w, h=data.h)
    return time.perf_counter() - start, bool(solution.fallback)


def decision(steps: int, num_train: int, seed: int, cvxpygen: Path | None) -> None:
    rng = np.random.default_rng(seed)
    z, u, v = planar_data(num_train + steps, rng)
    y = v + 0.05 * rng.standard_normal(v.shape)
    train = slice(0, num_train)
    multi = MultiOutputPosterior(
        [random_posterior(z[train], u[train], y[train, i], rng, NUM_INPUTS) for i in range(2)]
    )
    single = random_posterior(z[train], u[train, :1], y[train, 0], rng, 1)
    queries = z[num_train:]
    print(f"load average {os.getloadavg()[0]:.2f}; N = {num_train} per output, p = m = 2, "
          f"{steps} steps per row; times in us")  # fmt: skip
    print(f"{'family':<8} {'path':<16} {'median':>8} {'p99':>8} {'/ scalar':>9} {'fallbacks':>9}")
    for family in ("generic", "active"):
        steps_data = [random_instance(rng, family) for _ in range(steps)]
        bounds = {"u_min": steps_data[0].u_min, "u_max": steps_data[0].u_max}
        filters = {
            "direct": MultiInputFilter(2, 2, **bounds, method="direct"),
            "clarabel": MultiInputFilter(2, 2, **bounds, method="clarabel"),
        }
        if cvxpygen is not None:
            filters["cvxpygen"] = MultiInputFilter(2, 2, **bounds, method="clarabel")
            filters["cvxpygen"]._problem = cvxpygen_problem(cvxpygen)  # the generated solver
        scalar = ExactFilter(u_min=float(bounds["u_min"][0]), u_max=float(bounds["u_max"][0]))

        names = ["direct", "direct, solve", "clarabel", *(["cvxpygen"] * (cvxpygen is not None))]
        names += ["query alone", "direct filter", "clarabel filter"]
        names += [*(["cvxpygen filter"] * (cvxpygen is not None)), "scalar exact"]
        names += ["scalar query"]
        times: dict[str, list[float]] = {name: [] for name in names}
        fallbacks = dict.fromkeys(names, 0)
        for k in range(steps):
            form = multi.affine_form(queries[k])
            for name in names:
                solver = filters.get(name.split(",")[0].split(" ")[0])
                paths = (multi, single, solver, scalar)
                elapsed, fallback = timed_step(name, steps_data[k], queries[k], form, *paths)
                times[name].append(elapsed * 1e6)
                fallbacks[name] += fallback
        medians = {name: float(np.median(record)) for name, record in times.items()}
        for name in names:
            print(
                f"{family:<8} {name:<16} {medians[name]:>8.1f} "
                f"{np.percentile(times[name], 99):>8.1f} "
                f"{medians[name] / medians['scalar exact']:>8.2f}x {fallbacks[name]:>9}"
            )
        print(f"{'':<8} clarabel / direct medians: {medians['clarabel'] / medians['direct']:.1f}x")
        if cvxpygen is not None:
            print(
                f"{'':<8} cvxpygen / direct medians: {medians['cvxpygen'] / medians['direct']:.2f}x"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--num-train", type=int, default=250)
    parser.add_argument("--cvxpygen", type=Path, default=None, metavar="DIR")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    with threadpool_limits(limits=1):
        decision(args.steps, args.num_train, args.seed, args.cvxpygen)


if __name__ == "__main__":
    main()
