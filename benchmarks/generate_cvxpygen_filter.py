r"""Generate and build the cvxpygen solver of the multi-input filter for ``bench_multi_input_decision.py``.

Run (in an environment with cvxpygen, which is not a dependency of the package)::

    python benchmarks/generate_cvxpygen_filter.py /tmp/cpg/cpg_filter --solver default --check 2000
    python benchmarks/bench_multi_input_decision.py --cvxpygen /tmp/cpg/cpg_filter

The last part of the output directory is imported as a package: a Python identifier.

The problem is the reference's, ``CvxpyFilterProblem((2, 2, 1, (True, True), (True, True)))``
(p = m = 2, the CLF row only, both inputs boxed: the structure of the benchmark's ``generic``
and ``active`` families), handed to ``cvxpygen.cpg.generate_code(problem, code_dir=...,
solver=...)``; cvxpygen writes the C code and builds the Python extension ``cpg_module`` in
the output directory with ``pip install --no-build-isolation`` (scikit-build-core, CMake,
pybind11; Clarabel's C interface is built from its vendored Rust sources with cargo, which
fetches Clarabel.rs's dependencies from crates.io: without that registry the build stops at
``Could not resolve host: index.crates.io``). ``--solver`` defaults to ``CLARABEL`` (the
reference's solver); ``--solver default`` leaves the choice to cvxpygen (QOCOGEN, a generated
QOCO solver, for this second-order cone problem).

``--check N`` then compares the generated solver with the cvxpy + Clarabel reference on ``N``
instances of each of the ``generic`` and ``active`` families of
``tests/helpers/multi_input_reference.py`` (their own ``c``, ``Sigma``, bounds; both through
``MultiInputFilter.solve_form`` with ``method="clarabel"``, the cvxpygen one with the benchmark's
``cvxpygen_problem`` as its problem): the largest ``|du|`` (max norm), the largest objective gap
``(J_cpg - J_ref) / max(1, |J_ref|)`` of the helper's independent objective (and the most
negative, where cvxpygen found the lower objective) and the statuses. ``--skip-build`` checks
an existing build.
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the tests' instance families
sys.path.insert(0, str(Path(__file__).resolve().parent))  # the benchmark's cvxpygen wrapper

from bench_multi_input_decision import cvxpygen_problem

from flatgp_torch.control.multi_input_cvxpy import CvxpyFilterProblem
from flatgp_torch.control.multi_input_filter import MultiInputFilter
from tests.helpers.multi_input_reference import objective, random_instance

STRUCTURE = (2, 2, 1, (True, True), (True, True))
"""``(p, m, rows, lower_finite, upper_finite)`` of the benchmark's problems."""


def generate(directory: Path, solver: str | None) -> Path:
    """Generate and compile the solver of :data:`STRUCTURE` into ``directory``; the built module's path."""
    try:
        from cvxpygen import cpg
    except ImportError:
        raise SystemExit(
            "cvxpygen is not installed: pip install cvxpygen (outside the project venv)"
        ) from None
    problem = CvxpyFilterProblem(STRUCTURE).problem
    directory = directory.resolve()
    directory.parent.mkdir(parents=True, exist_ok=True)
    cwd = os.getcwd()
    os.chdir(directory.parent)  # cvxpygen imports ``<code_dir>.cpg_solver`` relative to the cwd
    try:
        cpg.generate_code(problem, code_dir=directory.name, solver=solver)
    finally:
        os.chdir(cwd)
    built = sorted(directory.glob("cpg_module*.so")) + sorted(directory.glob("cpg_module*.pyd"))
    if not built:  # cvxpygen does not check the exit code of its pip build
        raise SystemExit(f"cvxpygen did not build cpg_module in {directory} (see its output above)")
    return built[0]


def check(directory: Path, count: int, seed: int = 0) -> None:
    """Print the agreement of the build in ``directory`` with the reference (module docstring)."""
    generated = cvxpygen_problem(directory.resolve())
    rng = np.random.default_rng(seed)
    print(f"{generated.solver} build in {directory} against cvxpy + Clarabel, {count} per family")
    for family in ("generic", "active"):
        du, gaps, keys = [], [], []
        for _ in range(count):
            instance = random_instance(rng, family)
            bounds = {"u_min": instance.u_min, "u_max": instance.u_max}
            reference = MultiInputFilter(2, 2, **bounds, method="clarabel")
            candidate = MultiInputFilter(2, 2, **bounds, method="clarabel")
            candidate._problem = generated
            solutions = [
                f.solve_form(instance.c, instance.sigma, **instance.kwargs())
                for f in (reference, candidate)
            ]
            keys.append(tuple(solution.status for solution in solutions))
            du.append(float(np.max(np.abs(solutions[1].u - solutions[0].u))))
            j_ref, j_cpg = (objective(instance, solution.u) for solution in solutions)
            gaps.append((j_cpg - j_ref) / max(1.0, abs(j_ref)))
        du_all, gap_all = np.array(du), np.array(gaps)
        solved = np.array([not key[1].startswith("fallback") for key in keys])
        for label, mask in (("all", np.ones_like(solved)), ("both solved", solved)):
            print(
                f"{family:<8} {label:<12} {int(mask.sum()):>5}: max |du| {du_all[mask].max():.2e} "
                f"(median {np.median(du_all[mask]):.1e}; > 1e-4 on {int((du_all[mask] > 1e-4).sum())}), "
                f"objective gap max {gap_all[mask].max():.2e}, min {gap_all[mask].min():.2e} "
                f"(> 1e-5 on {int((gap_all[mask] > 1e-5).sum())})"
            )
        print(f"{'':<8} statuses (reference, cvxpygen): {dict(collections.Counter(keys))}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("directory", type=Path, help="output directory (replaced if it exists)")
    parser.add_argument(
        "--solver",
        default="CLARABEL",
        help="cvxpygen solver name, or 'default' (cvxpygen's choice)",
    )
    parser.add_argument("--check", type=int, default=0, metavar="N", help="instances per family")
    parser.add_argument("--skip-build", action="store_true", help="only check an existing build")
    args = parser.parse_args()
    if not args.skip_build:
        solver = None if args.solver.lower() == "default" else args.solver
        print(f"built {generate(args.directory, solver)}")
    if args.check:
        check(args.directory, args.check)


if __name__ == "__main__":
    main()
