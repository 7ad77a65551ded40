"""Wall time of fit_gp: one restart, 8 restarts (fit_gp's batching, and naive full batching), 8 sequential.

Usage::

    python benchmarks/bench_training.py                 # N in {250, 1000}
    python benchmarks/bench_training.py --large         # also N = 4000 (takes many minutes)
    python benchmarks/bench_training.py --sizes 250 500 --repeats 5
    python benchmarks/bench_training.py --sparse 128 256 --sizes 10000 100000 --threads 1

Every configuration runs the same number of Adam iterations on the same data (a known
control-affine function plus noise); "8 sequential" is eight separate ``fit_gp(restarts=1)`` calls
on freshly built models, the reference that batching must beat. Times are medians over
``--repeats`` interleaved runs after one warm-up fit. torch/BLAS threads are pinned with
threadpoolctl (``--threads``, default 2;
batching gains less with 1 thread, since it then only saves per-iteration overhead). The machine
is shared: the load average is printed before and after; report it with the numbers.

``--sparse M ...`` instead times :class:`~flatgp_torch.gp.sparse_model.SparseControlAffineGP`
fits (minibatch ELBO, ``--batch-size`` rows per Adam step) for each N and M: the median wall time
per optimiser step, which should not grow with N.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import torch
from threadpoolctl import threadpool_limits

from flatgp_torch.gp.fit import fit_gp
from flatgp_torch.gp.model import ControlAffineGP
from flatgp_torch.gp.restarts import restart_batch_size
from flatgp_torch.gp.sparse_model import SparseControlAffineGP

RESTARTS = 8


def make_data(num_data: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """z ~ N(0, I_2), u ~ U(-2, 2), v = sin(z0) + 0.5 z1 + (1 + 0.5 cos(z0)) u + noise."""
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(num_data, 2, generator=g, dtype=torch.float64)
    u = 4 * torch.rand(num_data, 1, generator=g, dtype=torch.float64) - 2
    v = torch.sin(z[:, 0]) + 0.5 * z[:, 1] + (1 + 0.5 * torch.cos(z[:, 0])) * u[:, 0]
    v = v + 0.05 * torch.randn(num_data, generator=g, dtype=torch.float64)
    return torch.cat([z, u], dim=-1), v


def timed(run: Callable[[], object]) -> float:
    start = time.perf_counter()
    run()
    return time.perf_counter() - start


def configurations(
    x: torch.Tensor, y: torch.Tensor, iterations: int
) -> dict[str, Callable[[], object]]:
    options = {"iterations": iterations, "progress": False}
    return {
        "1 restart": lambda: fit_gp(ControlAffineGP(x, y), **options),
        f"{RESTARTS} batched (fit_gp)": lambda: fit_gp(
            ControlAffineGP(x, y), restarts=RESTARTS, **options
        ),
        f"{RESTARTS} batched (naive)": lambda: fit_gp(
            ControlAffineGP(x, y), restarts=RESTARTS, restart_chunk=RESTARTS, **options
        ),
        f"{RESTARTS} sequential": lambda: [
            fit_gp(ControlAffineGP(x, y), **options) for _ in range(RESTARTS)
        ],
    }


def sparse_fit_time(x: torch.Tensor, y: torch.Tensor, num_inducing: int, **options) -> float:
    """Wall time of one sparse fit, construction and final full-data ELBO included."""
    return timed(lambda: fit_gp(SparseControlAffineGP(x, y, num_inducing=num_inducing), **options))


def sparse_step_times(
    sizes: list[int], inducing: list[int], iterations: int, batch_size: int, repeats: int
) -> None:
    r"""Print the median time per minibatch Adam step of sparse fits, for each N and M.

    A step's time is :math:`(t(2K) - t(K)) / K` for fits of :math:`K` and :math:`2K` steps, which
    removes the construction and the final full-data ELBO (which do grow with N).
    """
    header = f"{'N':>7} | {'M':>5} | {'batch':>5} | {'median ms / step':>16}"
    print(header)
    print("-" * len(header))
    for num_data in sizes:
        x, y = make_data(num_data, seed=num_data)
        for num_inducing in inducing:
            options = {"batch_size": batch_size, "progress": False}
            samples = [
                (
                    sparse_fit_time(x, y, num_inducing, iterations=2 * iterations, **options)
                    - sparse_fit_time(x, y, num_inducing, iterations=iterations, **options)
                )
                / iterations
                for _ in range(repeats)
            ]
            per_step_ms = 1e3 * statistics.median(samples)
            print(f"{num_data:>7} | {num_inducing:>5} | {batch_size:>5} | {per_step_ms:>16.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sizes", type=int, nargs="+", default=[250, 1000])
    parser.add_argument("--large", action="store_true", help="also N = 4000")
    parser.add_argument("--iterations", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--skip-naive-above", type=int, default=1000, help="skip naive batching above this N"
    )
    parser.add_argument("--sparse", type=int, nargs="+", metavar="M", help="time sparse fits")
    parser.add_argument("--batch-size", type=int, default=256, help="sparse minibatch size")
    args = parser.parse_args()
    if args.sparse:
        torch.set_num_threads(args.threads)
        with threadpool_limits(limits=args.threads):
            print(f"threads={args.threads} load average at start={os.getloadavg()[0]:.1f}")
            sparse_step_times(
                args.sizes, args.sparse, args.iterations, args.batch_size, args.repeats
            )
            print(f"load average at end={os.getloadavg()[0]:.1f}")
        return
    sizes = sorted(set(args.sizes) | ({4000} if args.large else set()))

    torch.set_num_threads(args.threads)
    with threadpool_limits(limits=args.threads):
        print(
            f"threads={args.threads} iterations={args.iterations} repeats={args.repeats} "
            f"load average at start={os.getloadavg()[0]:.1f} (2 cores, shared machine)"
        )
        x, y = make_data(100, seed=0)
        fit_gp(
            ControlAffineGP(x, y), iterations=5, restarts=2, progress=False
        )  # warm-up: lazy imports
        header = f"{'N':>5} | {'configuration':<22} | {'median s':>9} | {'/ 1 restart':>11} | {'/ 8 sequential':>14}"
        print(header)
        print("-" * len(header))
        for num_data in sizes:
            x, y = make_data(num_data, seed=num_data)
            runs = {
                name: run
                for name, run in configurations(x, y, args.iterations).items()
                if "naive" not in name or num_data <= args.skip_naive_above
            }
            times: dict[str, list[float]] = {name: [] for name in runs}
            for _ in range(
                args.repeats
            ):  # interleaved, so that load drift hits every configuration
                for name, run in runs.items():
                    times[name].append(timed(run))
            medians = {name: statistics.median(samples) for name, samples in times.items()}
            single, sequential = medians["1 restart"], medians[f"{RESTARTS} sequential"]
            for name, median in medians.items():
                label = name
                if name == f"{RESTARTS} batched (fit_gp)":
                    label += f" b={restart_batch_size(num_data, RESTARTS)}"
                print(
                    f"{num_data:>5} | {label:<22} | {median:>9.2f} | {median / single:>11.2f} | "
                    f"{median / sequential:>14.2f}"
                )
        print(f"load average at end={os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
