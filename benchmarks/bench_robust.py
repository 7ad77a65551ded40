"""Per-step cost of the robust LQR of [5]: inverse-GP posterior with its v-derivative, plus the bound.

Run: ``python benchmarks/bench_robust.py`` (``--num-train 250 --repeats 20000``).

Rows (median and 99th percentile of the wall time per call, interleaved so that a change of load
hits all alike, BLAS pinned to one thread):

* ``decision``: :meth:`InversePosterior.predict` at one ``(z, v)`` and :func:`ratio_bound` with
  the authors' arguments (``0, 1 + dmu/dv, sigma, std(dg/dv), 0``, ``p = sqrt(1 - 0.05)``);
* ``posterior``, ``bound``: the two parts alone;
* ``trsv``: one ``scipy.linalg.solve_triangular`` of the same size with one right-hand side
  (numpy itself has no triangular solve), the floor of any exact GP variance query.

The posterior is built from a random training set with the SE-ARD kernel; its cost does not
depend on the data.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable

import numpy as np
from scipy.linalg import solve_triangular
from threadpoolctl import threadpool_limits

from flatgp_torch.control.ratio_bound import ratio_bound
from flatgp_torch.gp.inverse_posterior import InversePosterior

STATE_DIM = 3
PROBABILITY = math.sqrt(1.0 - 0.05)


def make_posterior(num_train: int, rng: np.random.Generator) -> InversePosterior:
    inputs = rng.uniform(-2.0, 2.0, (num_train, STATE_DIM + 1))
    lengthscale = np.full(STATE_DIM + 1, 1.5)
    scaled = inputs / lengthscale
    squared = np.sum((scaled[:, None, :] - scaled[None, :, :]) ** 2, axis=-1)
    gram = np.exp(-0.5 * squared) + 1e-2 * np.eye(num_train)
    factor = np.linalg.cholesky(gram)
    targets = np.sin(inputs[:, -1]) + 0.1 * rng.standard_normal(num_train)
    weights = np.linalg.solve(gram, targets)
    return InversePosterior(inputs, weights, factor, lengthscale, 1.0)


def timings(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, np.ndarray]:
    """Wall time of each ``fn`` per call [s], called in turn, after one warm-up round."""
    record: dict[str, list[float]] = {name: [] for name in fns}
    for round_index in range(repeats + 1):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            elapsed = time.perf_counter() - start
            if round_index:
                record[name].append(elapsed)
    return {name: np.array(values) for name, values in record.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-train", type=int, default=250)
    parser.add_argument("--repeats", type=int, default=20000)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    posterior = make_posterior(args.num_train, rng)
    queries = rng.uniform(-2.0, 2.0, (64, STATE_DIM + 1))
    factor = np.linalg.cholesky(np.eye(args.num_train) + 0.1)
    rhs = rng.standard_normal(args.num_train)
    counter = iter(range(10**9))

    def query() -> np.ndarray:
        return queries[next(counter) % 64]

    def bound_of(prediction) -> object:
        return ratio_bound(
            PROBABILITY,
            0.0,
            1.0 + float(prediction.mean_derivative),
            math.sqrt(float(prediction.variance)),
            math.sqrt(float(prediction.derivative_variance)),
        )

    fixed = posterior.predict(queries[0, :STATE_DIM], float(queries[0, -1]))

    def decision() -> object:
        q = query()
        return bound_of(posterior.predict(q[:STATE_DIM], float(q[-1])))

    def posterior_only() -> object:
        q = query()
        return posterior.predict(q[:STATE_DIM], float(q[-1]))

    fns = {
        "decision": decision,
        "posterior": posterior_only,
        "bound": lambda: bound_of(fixed),
        "trsv": lambda: solve_triangular(factor, rhs, lower=True, check_finite=False),
    }
    with threadpool_limits(limits=1):
        measured = timings(fns, args.repeats)
    floor = float(np.median(measured["trsv"]))
    print(f"N = {args.num_train}, {args.repeats} calls each, BLAS 1 thread")
    print(f"{'row':<10} {'median us':>10} {'p99 us':>10} {'x trsv':>8}")
    for name, values in measured.items():
        median, p99 = np.median(values), np.percentile(values, 99)
        print(f"{name:<10} {1e6 * median:10.1f} {1e6 * p99:10.1f} {median / floor:8.1f}")


if __name__ == "__main__":
    main()
