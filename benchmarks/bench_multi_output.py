"""Per-query cost of the multi-output posterior (p flat outputs, m inputs) next to one output.

Run: ``python benchmarks/bench_multi_output.py`` (``--num-train 250 --repeats 3000``).

Models on the planar quadrotor's shapes (flat state n = 6, m = 2 inputs), ``N`` training points
per output, hyperparameters from the data-driven initialisation (the cost does not depend on
their values), exported and loaded as in a run. Timed, interleaved so that a change of load
hits all alike (medians and p99 of single queries, BLAS pinned to one thread):

* ``p = 1``: ``AffinePosterior.affine_form(z)`` of one output;
* ``p = 2``: ``MultiOutputPosterior.affine_form(z)`` of both outputs;
* ``p = 2, predict``: ``MultiOutputPosterior.predict(z, u)``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from flatgp_torch.gp.export import export_posterior
from flatgp_torch.gp.model import ControlAffineGP
from flatgp_torch.gp.multi_output_posterior import load_posterior

STATE_DIM, NUM_INPUTS = 6, 2


def models(num_train: int, num_outputs: int, rng: np.random.Generator) -> list[ControlAffineGP]:
    x = rng.uniform(-1.0, 1.0, size=(num_train, STATE_DIM + NUM_INPUTS))
    return [
        ControlAffineGP(x, np.sin(x[:, i]) + x[:, -1] * x[:, i + 1], num_inputs=NUM_INPUTS)
        for i in range(num_outputs)
    ]


def interleaved_times(fns: list[Callable[[], object]], repeats: int) -> list[np.ndarray]:
    """Wall times of each ``fn``, called in turn, after one warm-up round."""
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats + 1):
        for fn, record in zip(fns, times, strict=True):
            start = time.perf_counter()
            fn()
            record.append(time.perf_counter() - start)
    return [np.array(record[1:]) for record in times]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-train", type=int, default=250)
    parser.add_argument("--repeats", type=int, default=3000)
    arguments = parser.parse_args()
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as directory:
        single = load_posterior(
            export_posterior(models(arguments.num_train, 1, rng)[0], Path(directory) / "p1")
        )
        multi = load_posterior(
            export_posterior(models(arguments.num_train, 2, rng), Path(directory) / "p2")
        )
    queries = rng.uniform(-1.0, 1.0, size=(arguments.repeats + 1, STATE_DIM))
    inputs = rng.normal(size=(arguments.repeats + 1, NUM_INPUTS))
    counter = iter(range(10**9))

    def cycling(fn: Callable[[int], object]) -> Callable[[], object]:
        return lambda: fn(next(counter) % len(queries))

    cases = {
        "p = 1, affine_form": cycling(lambda k: single.affine_form(queries[k])),
        "p = 2, affine_form": cycling(lambda k: multi.affine_form(queries[k])),
        "p = 2, predict": cycling(lambda k: multi.predict(queries[k], inputs[k])),
    }
    with threadpool_limits(limits=1):
        times = interleaved_times(list(cases.values()), arguments.repeats)
    reference = float(np.median(times[0]))
    print(f"N = {arguments.num_train} per output, n = {STATE_DIM}, m = {NUM_INPUTS}, 1 BLAS thread")
    print(f"{'query':<22} {'median [us]':>12} {'p99 [us]':>10} {'/ p = 1':>8}")
    for (name, _), record in zip(cases.items(), times, strict=True):
        median = float(np.median(record))
        print(
            f"{name:<22} {1e6 * median:>12.1f} {1e6 * np.percentile(record, 99):>10.1f} "
            f"{median / reference:>7.2f}x"
        )


if __name__ == "__main__":
    main()
