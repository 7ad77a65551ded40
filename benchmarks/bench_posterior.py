"""Latency and throughput of the numpy posterior runtime against gpytorch and bare BLAS.

Run: ``python benchmarks/bench_posterior.py`` (a few minutes; ``--sizes 100 250`` for a subset).

* single query: median wall time of ``AffinePosterior.affine_form(z)`` for one ``z``, against
  gpytorch's eval-mode prediction of the same model at three inputs ``u`` (what recovering the
  gammas from gpytorch costs), exact Cholesky, after its prediction cache is built;
* at the largest N: the bandwidth of a query (bytes of the triangular factor it reads per
  second) against a plain copy of an array of the factor's size (bytes read + written / s);
* batch: 10,000 queries at N = 1000 against one ``scipy.linalg.solve_triangular`` with the same
  20,000 right-hand sides.

BLAS (numpy and torch) is pinned to one thread, as in the per-step control loop.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import gpytorch
import numpy as np
import torch
from scipy.linalg import solve_triangular
from threadpoolctl import threadpool_limits

from flatgp_torch.gp.export import export_posterior
from flatgp_torch.gp.model import ControlAffineGP
from flatgp_torch.gp.posterior import AffinePosterior, load_posterior

STATE_DIM = 3


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def interleaved_medians(fns: list[Callable[[], object]], repeats: int) -> list[float]:
    """Median wall times of each ``fn``, called in turn (so that a change of load hits all alike)."""
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats + 1):  # the first round is a warm-up
        for fn, record in zip(fns, times, strict=True):
            start = time.perf_counter()
            fn()
            record.append(time.perf_counter() - start)
    return [statistics.median(record[1:]) for record in times]


def make_model(num_train: int, rng: np.random.Generator) -> ControlAffineGP:
    x = rng.uniform(-2.0, 2.0, (num_train, STATE_DIM + 1))
    y = np.sin(x[:, 0]) + (1.5 + np.cos(x[:, 1])) * x[:, -1] + 0.05 * rng.standard_normal(num_train)
    return ControlAffineGP(torch.from_numpy(x), torch.from_numpy(y)).eval()


def exported(model: ControlAffineGP, directory: Path) -> AffinePosterior:
    return load_posterior(
        export_posterior(model, directory / f"n{model.train_targets.numel()}.safetensors")
    )


def single_query_row(num_train: int, directory: Path, rng: np.random.Generator) -> dict[str, float]:
    model = make_model(num_train, rng)
    posterior = exported(model, directory)
    queries = rng.uniform(-2.0, 2.0, (64, STATE_DIM))
    counter = iter(range(10**9))

    def ours() -> object:
        return posterior.affine_form(queries[next(counter) % 64])

    repeats = 3000 if num_train <= 1000 else 300
    ours_s = median_seconds(ours, repeats)
    x_ref = torch.from_numpy(
        np.concatenate([np.repeat(queries[:1], 3, 0), [[-1.0], [0.0], [1.0]]], 1)
    )

    def reference() -> object:
        with torch.no_grad(), gpytorch.settings.max_cholesky_size(10**6):
            prediction = model(x_ref)
            return prediction.mean, prediction.variance

    reference_s = median_seconds(reference, 200 if num_train <= 1000 else 5)
    return {"N": num_train, "ours_us": ours_s * 1e6, "gpytorch_us": reference_s * 1e6}


def bandwidth_row(num_train: int, directory: Path, rng: np.random.Generator) -> dict[str, float]:
    model = make_model(num_train, rng)
    start = time.perf_counter()
    path = export_posterior(model, directory / "bandwidth.safetensors")
    export_s = time.perf_counter() - start
    start = time.perf_counter()
    posterior = load_posterior(path)
    load_s = time.perf_counter() - start
    z = rng.uniform(-2.0, 2.0, STATE_DIM)
    source = rng.standard_normal((num_train, num_train))
    target = np.empty_like(source)
    query_s, copy_s = interleaved_medians(
        [lambda: posterior.affine_form(z), lambda: np.copyto(target, source)], 60
    )
    triangle_bytes = 8 * num_train * (num_train + 1) / 2
    query_gbs = triangle_bytes / query_s / 1e9
    copy_gbs = 2 * source.nbytes / copy_s / 1e9
    return {
        "N": num_train,
        "export_s": export_s,
        "load_s": load_s,
        "query_ms": query_s * 1e3,
        "query_GBs": query_gbs,
        "copy_ms": copy_s * 1e3,
        "copy_GBs": copy_gbs,
        "ratio": query_gbs / copy_gbs,
    }


def batch_row(
    num_train: int, num_queries: int, directory: Path, rng: np.random.Generator
) -> dict[str, float]:
    model = make_model(num_train, rng)
    posterior = exported(model, directory)
    queries = rng.uniform(-2.0, 2.0, (num_queries, STATE_DIM))
    batch_s = median_seconds(lambda: posterior.affine_form(queries), 3)
    factor = np.linalg.cholesky(
        model.covar_module(model.train_inputs[0]).to_dense().detach().numpy()
        + float(model.likelihood.noise.detach()) * np.eye(num_train)
    )
    rhs = np.asfortranarray(rng.standard_normal((num_train, 2 * num_queries)))
    solve_s = median_seconds(
        lambda: solve_triangular(factor, rhs, lower=True, check_finite=False), 3
    )
    return {
        "N": num_train,
        "queries": num_queries,
        "ours_s": batch_s,
        "trsm_s": solve_s,
        "ratio": batch_s / solve_s,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100, 250, 1000, 4000])
    parser.add_argument("--batch-n", type=int, default=1000)
    parser.add_argument("--batch-queries", type=int, default=10_000)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    torch.set_num_threads(1)
    with threadpool_limits(limits=1), tempfile.TemporaryDirectory() as tmp:
        directory = Path(tmp)
        print("single query: affine_form(z) vs gpytorch eval mode at u in {-1, 0, 1}")
        print(f"{'N':>6} {'ours [us]':>11} {'gpytorch [us]':>14} {'speed-up':>9}")
        for num_train in args.sizes:
            row = single_query_row(num_train, directory, rng)
            print(
                f"{row['N']:>6} {row['ours_us']:>11.1f} {row['gpytorch_us']:>14.1f} "
                f"{row['gpytorch_us'] / row['ours_us']:>8.1f}x"
            )
        largest = max(args.sizes)
        row = bandwidth_row(largest, directory, rng)
        print(
            f"\nmemory bandwidth at N = {largest} (query reads the {8 * largest**2 / 2**20 / 2:.0f} MiB triangle)"
        )
        print(
            f"  query {row['query_ms']:.2f} ms = {row['query_GBs']:.1f} GB/s; copy of the "
            f"{8 * largest**2 / 2**20:.0f} MiB factor {row['copy_ms']:.2f} ms = {row['copy_GBs']:.1f} GB/s; "
            f"ratio {100 * row['ratio']:.0f}% (target >= 50%)"
        )
        print(f"  export {row['export_s']:.2f} s, load (incl. L^-1) {row['load_s']:.2f} s")
        row = batch_row(args.batch_n, args.batch_queries, directory, rng)
        print(
            f"\nbatch: {row['queries']} queries at N = {row['N']}: {row['ours_s']:.3f} s; "
            f"solve_triangular with {2 * row['queries']} RHS {row['trsm_s']:.3f} s; "
            f"ratio {row['ratio']:.2f} (target <= 2)"
        )


if __name__ == "__main__":
    main()
