r"""The sparse control-affine posterior against the exact one: per-step cost, training at scale, accuracy.

Run: ``python benchmarks/bench_sparse.py`` (all three parts, about 15 minutes), or one part with
``--part per-step`` / ``--part training`` / ``--part accuracy``. BLAS and torch run on one thread.

* ``per-step``: median wall time of one ``AffinePosterior.affine_form(z)``, interleaved in one
  run, of exported exact posteriors at N = 250 / 1000 / 4000 (``--exact-sizes``) and sparse ones
  at M = 128 / 256 / 512 (``--inducing``); the N beyond which each sparse posterior is the
  cheaper one (exact times interpolated log-log between measured N). Then the two ways to
  evaluate the sparse variance :math:`k^\top Q k`, :math:`Q = L^{-\top}(S - I)L^{-1}` (one
  product with the stored :math:`Q`) and the runtime's factors :math:`\lVert R^\top L^{-1}
  k\rVert^2 - \lVert L^{-1} k\rVert^2` (two): time of the variance step and largest error of
  :math:`\Sigma` against gpytorch's predictive variance, at the strategy's jitter.
* ``training``: the data of ``configs/quadrotor_1d_large.yaml`` (collected as ``train.py``
  does), the config's sparse fit on N = 100k (``--train-sizes``: evenly spaced subsets) with
  M = 256: wall time, the minibatch ELBO against time (steps take equal time: wall time / steps
  per step), the convergence (mean ELBO of the last tenth of the steps minus that of the tenth
  before), the full-data ELBO, the peak resident memory of the fit (a fresh process per N) and
  the load average.
* ``accuracy``: the paper config with N = 2000 training points (a 31.25 s run, reference
  amplitude 0.2), the exact GP (the config's fit) against the sparse one with M = 256 on the
  same data: RMSE of the mean against the true flat input, the median ratio of the sparse to
  the exact variance and the coverage of ``beta_half`` sigma, on the held-out block and the
  nominal LQR's evaluation rollout.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import resource
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from flatgp_torch.config import load_config
from flatgp_torch.gp.export import export_posterior
from flatgp_torch.gp.model import ControlAffineGP
from flatgp_torch.gp.posterior import AffinePosterior, load_posterior
from flatgp_torch.gp.posterior_file import read_posterior_file
from flatgp_torch.gp.sparse_arrays import sparse_posterior_arrays
from flatgp_torch.gp.sparse_model import SparseControlAffineGP
from flatgp_torch.pipelines.collect import collect_training_data, split_indices, subset
from flatgp_torch.pipelines.components import build_components
from flatgp_torch.pipelines.gp_fits import fit_forward
from flatgp_torch.pipelines.posterior_check import (
    PosteriorCheck,
    _beta_half,
    evaluation_reference_rollout,
)

STATE_DIM = 3
ROOT = Path(__file__).resolve().parents[1]
LARGE_CONFIG = ROOT / "configs" / "quadrotor_1d_large.yaml"
PAPER_CONFIG = ROOT / "configs" / "quadrotor_1d.yaml"
ACCURACY_OVERRIDES = (
    "training.duration=31.25",
    "training.reference.amplitude=0.2",
    "training.num_points=2000",
)


def interleaved_medians(fns: list[Callable[[], object]], repeats: int) -> list[float]:
    """Median wall times of each ``fn``, called in turn (so that a change of load hits all alike)."""
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats + 1):  # the first round is a warm-up
        for fn, record in zip(fns, times, strict=True):
            start = time.perf_counter()
            fn()
            record.append(time.perf_counter() - start)
    return [statistics.median(record[1:]) for record in times]


def synthetic_data(num_train: int, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    x = rng.uniform(-2.0, 2.0, (num_train, STATE_DIM + 1))
    y = np.sin(x[:, 0]) + (1.5 + np.cos(x[:, 1])) * x[:, -1] + 0.05 * rng.standard_normal(num_train)
    return torch.from_numpy(x), torch.from_numpy(y)


def random_sparse_model(num_inducing: int, rng: np.random.Generator) -> SparseControlAffineGP:
    r"""A sparse model with random :math:`\mu` and a dense lower-triangular :math:`R` (the cost of a
    query does not depend on their values; the error does, through :math:`S - I`)."""
    model = SparseControlAffineGP(*synthetic_data(4 * num_inducing, rng), num_inducing=num_inducing)
    distribution = model.variational_strategy._variational_distribution
    factor = 0.5 * np.eye(num_inducing) + np.tril(
        rng.standard_normal((num_inducing, num_inducing)) / np.sqrt(num_inducing), -1
    )
    with torch.no_grad():
        distribution.variational_mean.copy_(torch.from_numpy(rng.standard_normal(num_inducing)))
        distribution.chol_variational_covar.copy_(torch.from_numpy(factor))
    return model.eval()


def per_step(exact_sizes: list[int], inducing: list[int], repeats: int) -> None:
    rng = np.random.default_rng(0)
    queries = rng.uniform(-2.0, 2.0, (64, STATE_DIM))
    posteriors: list[tuple[str, int, AffinePosterior]] = []
    sparse_models = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in exact_sizes:
            model = ControlAffineGP(*synthetic_data(n, rng)).eval()
            path = export_posterior(model, Path(tmp) / f"exact{n}.safetensors")
            posteriors.append(("exact", n, load_posterior(path)))
        for m in inducing:
            sparse_models[m] = random_sparse_model(m, rng)
            path = export_posterior(sparse_models[m], Path(tmp) / f"sparse{m}.safetensors")
            posteriors.append(("sparse", m, load_posterior(path)))
    counter = iter(range(10**9))

    def query(posterior: AffinePosterior) -> Callable[[], object]:
        return lambda: posterior.affine_form(queries[next(counter) % 64])

    medians = interleaved_medians([query(p) for _, _, p in posteriors], repeats)
    times = {(kind, size): s * 1e6 for (kind, size, _), s in zip(posteriors, medians, strict=True)}
    print("\nper-step affine_form (one query, BLAS 1 thread), median us")
    print("| posterior | size | affine_form [us] |\n|---|---|---|")
    for (kind, size), us in times.items():
        print(f"| {kind} | {'N' if kind == 'exact' else 'M'} = {size} | {us:.1f} |")
    log_n = np.log([n for n in exact_sizes])
    log_t = np.log([times["exact", n] for n in exact_sizes])
    for m in inducing:
        sparse_us = times["sparse", m]
        if sparse_us <= times["exact", exact_sizes[0]]:
            where = f"at every measured N (already at N = {exact_sizes[0]})"
        elif sparse_us > times["exact", exact_sizes[-1]]:
            where = f"beyond the measured N (> {exact_sizes[-1]})"
        else:
            where = f"beyond N ~ {np.exp(np.interp(np.log(sparse_us), log_t, log_n)):.0f}"
        ratio = sparse_us / times["exact", exact_sizes[0]]
        print(
            f"sparse M = {m}: {ratio:.2f}x exact N = {exact_sizes[0]}; cheaper than exact {where}"
        )
    variance_forms(sparse_models, queries)


def variance_forms(models: dict[int, SparseControlAffineGP], queries: np.ndarray) -> None:
    r"""The variance step of a query, :math:`\Sigma - \operatorname{diag}(\kappa)`, in the Q form and
    the factor form: time per query and largest error against gpytorch over ``queries``."""
    print("\nsparse variance step: stored Q (one product) vs factors L^-1, R (two), BLAS 1 thread")
    print("| M | Q form [us] | factor form [us] | max abs error Q | max abs error factors |")
    print("|---|---|---|---|---|")
    for m, model in models.items():
        with tempfile.TemporaryDirectory() as tmp:
            path = export_posterior(model, Path(tmp) / "p.safetensors")
            posterior, (contents, _) = load_posterior(path), read_posterior_file(path)
        inverse_t = np.ascontiguousarray(np.linalg.inv(contents.cholesky_factor).T)
        factor = contents.variational_factor
        q = sparse_posterior_arrays(model).variance_matrix
        prior = posterior._prior_covariance  # diag(kappa) + eps e_0 e_0^T
        rows = posterior._kernel_vectors(queries)  # (2, B, M): k_0, k_1 of each query

        def q_form(r: np.ndarray, q: np.ndarray = q) -> np.ndarray:
            return r @ q @ r.T

        def factor_form(
            r: np.ndarray, inverse_t: np.ndarray = inverse_t, factor: np.ndarray = factor
        ) -> np.ndarray:
            w = r @ inverse_t
            v = w @ factor
            return v @ v.T - w @ w.T

        first = np.ascontiguousarray(rows[:, 0])
        q_s, factor_s = interleaved_medians(
            [lambda r=first: q_form(r), lambda r=first: factor_form(r)], 2000
        )
        x = np.column_stack([np.repeat(queries, 3, 0), np.tile([-1.0, 0.0, 1.0], len(queries))])
        with torch.no_grad():
            reference = model(torch.from_numpy(x)).variance.numpy().reshape(-1, 3)
        errors = {"q": 0.0, "factor": 0.0}
        for b in range(len(queries)):
            r = np.ascontiguousarray(rows[:, b])
            for name, form in (("q", q_form), ("factor", factor_form)):
                sigma = prior + form(r)
                predicted = [np.array([1.0, u]) @ sigma @ np.array([1.0, u]) for u in (-1, 0, 1)]
                errors[name] = max(errors[name], float(np.max(np.abs(predicted - reference[b]))))
        print(
            f"| {m} | {q_s * 1e6:.1f} | {factor_s * 1e6:.1f} | {errors['q']:.2e} | {errors['factor']:.2e} |"
        )


def _train_child(size: int, queue: Any) -> None:
    """One training run in a fresh process (its own peak memory): collect, subsample, fit, report."""
    config = load_config(LARGE_CONFIG)
    components = build_components(config)
    start = time.perf_counter()
    full = collect_training_data(components)
    collect_s = time.perf_counter() - start
    train_index, _ = split_indices(
        full.num_points, config.training.num_points, config.training.num_held_out
    )
    train_index = train_index[
        np.unique(np.linspace(0, len(train_index) - 1, size).round().astype(int))
    ]
    data = subset(full, train_index)
    del full
    before_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    model, record = fit_forward(components, data)
    queue.put(
        {
            "N": data.num_points,
            "M": model.num_inducing,
            "collect_s": collect_s,
            "fit_s": record.wall_time_s,
            "trace": -record.loss_history[0],
            "final_elbo": -float(record.final_loss[0]),
            "peak_before_fit_MiB": before_kib / 1024,
            "peak_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        }
    )


def training(sizes: list[int]) -> None:
    context = multiprocessing.get_context("spawn")
    config = load_config(LARGE_CONFIG).gp
    print(
        f"\nsparse training ({LARGE_CONFIG.name}: M = {config.inducing_points}, batch "
        f"{config.batch_size}, {config.iterations} Adam steps, lr {config.lr})"
    )
    print(
        "| N | fit [s] | full-data ELBO / point | last-tenth ELBO change | peak RSS [MiB] "
        "(after collection) | load average at start |\n|---|---|---|---|---|---|"
    )
    traces = {}
    for size in sizes:
        load = os.getloadavg()[0]
        queue = context.Queue()
        child = context.Process(target=_train_child, args=(size, queue))
        child.start()
        row = queue.get()
        child.join()
        trace = row["trace"]
        tenth = max(1, len(trace) // 10)
        change = float(np.mean(trace[-tenth:]) - np.mean(trace[-2 * tenth : -tenth]))
        traces[row["N"]] = (row["fit_s"], trace)
        print(
            f"| {row['N']} | {row['fit_s']:.0f} | {row['final_elbo']:.4f} | {change:+.4f} | "
            f"{row['peak_MiB']:.0f} ({row['peak_before_fit_MiB']:.0f}) | {load:.2f} |"
        )
    for n, (fit_s, trace) in traces.items():
        steps = np.linspace(0, len(trace) - 1, 11).round().astype(int)
        window = max(1, len(trace) // 50)
        print(f"\nN = {n}: minibatch ELBO / point against time (mean of {window} steps)")
        print("| t [s] | ELBO |\n|---|---|")
        for step in steps:
            mean = np.mean(trace[max(0, step - window + 1) : step + 1])
            print(f"| {fit_s * (step + 1) / len(trace):.0f} | {mean:.4f} |")


def accuracy(inducing: int) -> None:
    config = load_config(PAPER_CONFIG, list(ACCURACY_OVERRIDES))
    sparse_config = load_config(
        PAPER_CONFIG,
        [
            *ACCURACY_OVERRIDES,
            f"gp.inducing_points={inducing}",
            "gp.batch_size=500",
            "gp.optimizer=adam",
            "gp.lr=0.02",
            "gp.iterations=1500",
            "gp.restarts=1",
        ],
    )
    components = build_components(config)
    full = collect_training_data(components)
    train_index, held_out_index = split_indices(
        full.num_points, config.training.num_points, config.training.num_held_out
    )
    data, held_out = subset(full, train_index), subset(full, held_out_index)
    rollout = evaluation_reference_rollout(components)
    beta_half = _beta_half(config)
    checks = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, cfg in (("exact", config), (f"sparse M = {inducing}", sparse_config)):
            start = time.perf_counter()
            model, _ = fit_forward(build_components(cfg), data)
            fit_s = time.perf_counter() - start
            posterior = load_posterior(export_posterior(model, Path(tmp) / "p.safetensors"))
            checks[name] = (
                fit_s,
                {
                    "held-out block": PosteriorCheck.of(
                        posterior,
                        components.nominal,
                        held_out.t,
                        held_out.z_true,
                        held_out.u,
                        held_out.v_true,
                        beta_half,
                    ),
                    "evaluation rollout": PosteriorCheck.of(
                        posterior,
                        components.nominal,
                        rollout.t,
                        rollout.z_true,
                        rollout.u,
                        rollout.v_true,
                        beta_half,
                    ),
                },
            )
    print(
        f"\naccuracy at N = {data.num_points} (paper config, {', '.join(ACCURACY_OVERRIDES)}), "
        f"coverage of {beta_half:g} sigma"
    )
    print("| GP | fit [s] | set | mean RMSE | variance ratio (median, sparse / exact) | coverage |")
    print("|---|---|---|---|---|---|")
    exact_checks = checks["exact"][1]
    for name, (fit_s, sets) in checks.items():
        for set_name, check in sets.items():
            ratio = np.median(check.sigma**2 / exact_checks[set_name].sigma ** 2)
            rmse = np.sqrt(np.mean((check.mean - check.v_true) ** 2))
            coverage = np.mean(np.abs(check.mean - check.v_true) <= beta_half * check.sigma)
            print(
                f"| {name} | {fit_s:.0f} | {set_name} | {rmse:.4f} | {ratio:.3f} | {coverage:.1%} |"
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=["per-step", "training", "accuracy"], action="append")
    parser.add_argument("--exact-sizes", type=int, nargs="+", default=[250, 1000, 4000])
    parser.add_argument("--inducing", type=int, nargs="+", default=[128, 256, 512])
    parser.add_argument("--train-sizes", type=int, nargs="+", default=[100_000])
    parser.add_argument("--repeats", type=int, default=2000)
    args = parser.parse_args()
    parts = args.part or ["per-step", "training", "accuracy"]
    torch.set_num_threads(1)
    runs = {
        "per-step": lambda: per_step(args.exact_sizes, args.inducing, args.repeats),
        "training": lambda: training(args.train_sizes),
        "accuracy": lambda: accuracy(256),
    }
    with threadpool_limits(limits=1):
        for part in parts:
            print(f"\n[{part}] load average (1, 5, 15 min) at start: {os.getloadavg()}")
            runs[part]()


if __name__ == "__main__":
    main()
