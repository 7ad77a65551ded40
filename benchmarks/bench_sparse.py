r"""The sparse control-affine posterior against the exact one: per-step cost, training at scale, accuracy.

Run: ``python benchmarks/bench_sparse.py`` (all four parts, about 25 minutes), or some with
``--part per-step`` / ``training`` / ``accuracy`` / ``tracking``. BLAS and torch run on one thread.
``--cache DIR`` keeps the two N = 2000 fits of the last two parts (the exact one takes minutes) in
``DIR``, each file named by a hash of its config and training data, and a re-run reads them.

* ``per-step``: median wall time of one ``AffinePosterior.affine_form(z)``, interleaved in one
  run, of exported exact posteriors at N = 250 / 1000 / 4000 (``--exact-sizes``) and sparse ones
  at M = 128 / 256 / 512 (``--inducing``); the N beyond which each sparse posterior is the
  cheaper one (exact times interpolated log-log between measured N). Then three ways to
  evaluate the sparse variance :math:`k^\top Q k`, :math:`Q = L^{-\top}(S - I)L^{-1}`: the
  runtime's :math:`\lVert H_+ k\rVert^2 - \lVert H_- k\rVert^2` (one product,
  :mod:`flatgp_torch.gp.variance_factor`), one product with the stored :math:`Q`, and the factors
  :math:`\lVert R^\top L^{-1} k\rVert^2 - \lVert L^{-1} k\rVert^2` (two, the runtime before):
  time of the variance step and largest error of the variance against gpytorch's, at random
  queries and where the variance is near zero (:math:`S \approx 0`, at inducing points).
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
* ``tracking``: closed-loop rollouts with each of these two posteriors (both fitted on the EKF
  targets; one posterior serves both panels), through the evaluation pipeline's own tasks
  (:func:`~flatgp_torch.pipelines.rollout_tasks.run_batch`, in this process): the paper config's
  grid (references, both input-bound settings, true-state and EKF feedback) with the nominal LQR
  and the controllers that read the forward GP, exact solvers (:data:`TRACKING_CONTROLLERS`),
  sensor-noise seed 0; the mean tracking error per controller, setting and :math:`\omega`.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import hashlib
import multiprocessing
import os
import resource
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from flatgp_torch.config import ExperimentConfig, load_config
from flatgp_torch.data import TrainingData
from flatgp_torch.gp.export import export_posterior
from flatgp_torch.gp.model import ControlAffineGP
from flatgp_torch.gp.posterior import AffinePosterior, load_posterior
from flatgp_torch.gp.posterior_file import read_posterior_file
from flatgp_torch.gp.sparse_model import SparseControlAffineGP
from flatgp_torch.pipelines.collect import collect_training_data, split_indices, subset
from flatgp_torch.pipelines.components import Components, build_components
from flatgp_torch.pipelines.evaluate import rollout_specs
from flatgp_torch.pipelines.gp_fits import fit_forward
from flatgp_torch.pipelines.posterior_check import (
    PosteriorCheck,
    _beta_half,
    evaluation_reference_rollout,
)
from flatgp_torch.pipelines.rollout_tasks import (
    PanelFiles,
    TaskContext,
    batches,
    config_json,
    run_batch,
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
#: The paper config's entries run by ``--part tracking``: the controllers that read the forward
#: GP, with the exact solvers, and the nominal LQR as the yardstick.
TRACKING_CONTROLLERS = ("nominal_lqr", "closed_form", "constrained_qp", "socp")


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


def near_zero_variance(model: SparseControlAffineGP) -> SparseControlAffineGP:
    r"""A copy of ``model`` with :math:`R = 10^{-4} I` (:math:`S \approx 0`): at an inducing point the
    variance is of the order of the jitter, :math:`k(x, x) + k^\top Q k` cancels."""
    model = copy.deepcopy(model).train()
    distribution = model.variational_strategy._variational_distribution
    with torch.no_grad():
        distribution.chol_variational_covar.copy_(1e-4 * torch.eye(model.num_inducing))
    return model.eval()


def variance_form_functions(path: Path) -> dict[str, Callable[[np.ndarray], np.ndarray]]:
    r"""The variance correction :math:`\Sigma - \operatorname{diag}(\kappa) - \epsilon e_0 e_0^\top`
    of the kernel vectors ``rows (m + 1, M)`` of one query, three ways: the runtime's (one product
    with its split factor :math:`H`), the stored :math:`Q` (one product) and the factors
    :math:`L^{-1}`, :math:`R` (two), the last two computed here from the file."""
    posterior, (contents, _) = load_posterior(path), read_posterior_file(path)
    inverse_t = np.ascontiguousarray(np.linalg.inv(contents.cholesky_factor).T)  # L^-T
    factor = contents.variational_factor
    middle = factor @ factor.T - np.eye(len(factor))
    q = inverse_t @ middle @ inverse_t.T
    q = 0.5 * (q + q.T)

    def factors(r: np.ndarray) -> np.ndarray:
        w = r @ inverse_t
        v = w @ factor
        return v @ v.T - w @ w.T

    return {
        "runtime": lambda r: -posterior._reduction(posterior._factor_product(r)),
        "stored Q": lambda r: r @ q @ r.T,
        "factors": factors,
    }


def variance_form_errors(
    model: SparseControlAffineGP, path: Path, z: np.ndarray, u: np.ndarray
) -> dict[str, float]:
    """Largest absolute error of each form's variance against gpytorch's at ``(z, u)``."""
    posterior = load_posterior(path)
    rows = posterior._kernel_vectors(z)  # (2, B, M)
    with torch.no_grad():
        reference = model(torch.from_numpy(np.column_stack([z, u]))).variance.numpy()
    u_bar = np.column_stack([np.ones(len(u)), u])
    errors = {}
    for name, form in variance_form_functions(path).items():
        sigma = [
            posterior._prior_covariance + form(np.ascontiguousarray(r))
            for r in rows.transpose(1, 0, 2)
        ]
        predicted = np.einsum("bi,bij,bj->b", u_bar, np.array(sigma), u_bar)
        errors[name] = float(np.max(np.abs(predicted - reference)))
    return errors


def variance_forms(models: dict[int, SparseControlAffineGP], queries: np.ndarray) -> None:
    r"""The variance step of a query in the three forms of :func:`variance_form_functions`: time
    per query, and the largest error against gpytorch over ``queries`` (:math:`u = -1, 0, 1`) and
    at 64 inducing points of :func:`near_zero_variance` (variance ~1e-6)."""
    names = ("runtime", "stored Q", "factors")
    print(
        "\nsparse variance step (BLAS 1 thread): runtime (split factor H, one product), "
        "stored Q (one product), factors L^-1, R (two); max abs error vs gpytorch"
    )
    print(
        "| M | "
        + " | ".join(f"{n} [us]" for n in names)
        + " | "
        + " | ".join(f"error {n}" for n in names)
        + " | near-zero error "
        + " | near-zero error ".join(names)
        + " |\n|---|"
        + "---|" * 9
    )
    rng = np.random.default_rng(1)
    for m, model in models.items():
        with tempfile.TemporaryDirectory() as tmp:
            path = export_posterior(model, Path(tmp) / "p.safetensors")
            rows = np.ascontiguousarray(load_posterior(path)._kernel_vectors(queries[:1])[:, 0])
            forms = variance_form_functions(path)
            times = interleaved_medians([lambda f=f, r=rows: f(r) for f in forms.values()], 2000)
            z = np.repeat(queries, 3, 0)
            u = np.tile([-1.0, 0.0, 1.0], len(queries))[:, None]
            errors = variance_form_errors(model, path, z, u)
            small = near_zero_variance(model)
            inducing = small.variational_strategy.inducing_points.detach().numpy()
            at = inducing[rng.choice(m, 64, replace=False)]
            small_path = export_posterior(small, Path(tmp) / "small.safetensors")
            small_errors = variance_form_errors(
                small, small_path, at[:, :STATE_DIM], at[:, STATE_DIM:]
            )
        print(
            f"| {m} | "
            + " | ".join(f"{t * 1e6:.1f}" for t in times)
            + " | "
            + " | ".join(f"{errors[n]:.1e}" for n in names)
            + " | "
            + " | ".join(f"{small_errors[n]:.1e}" for n in names)
            + " |"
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


def n2000_configs(inducing: int) -> dict[str, ExperimentConfig]:
    """The exact GP's config (the paper's fit) and the sparse one's, by GP name."""
    sparse = [
        f"gp.inducing_points={inducing}",
        "gp.batch_size=500",
        "gp.optimizer=adam",
        "gp.lr=0.02",
        "gp.iterations=1500",
        "gp.restarts=1",
    ]
    return {
        "exact": load_config(PAPER_CONFIG, list(ACCURACY_OVERRIDES)),
        f"sparse M = {inducing}": load_config(PAPER_CONFIG, [*ACCURACY_OVERRIDES, *sparse]),
    }


class LargeDataFits(NamedTuple):
    """Both GPs of the N = 2000 parts, fitted on the same data: posterior file and fit time by GP
    name, the components of the paper config and the held-out block."""

    components: Components
    held_out: TrainingData
    num_points: int
    files: dict[str, Path]
    fit_s: dict[str, float]


@functools.cache
def large_data_fits(inducing: int, cache: Path) -> LargeDataFits:
    """Collect the N = 2000 data and fit both GPs, or read a fit from ``cache``: a file is named by
    a hash of its config and training data, so a changed config or data set fits again."""
    configs = n2000_configs(inducing)
    components = build_components(configs["exact"])
    config = components.config
    full = collect_training_data(components)
    train_index, held_out_index = split_indices(
        full.num_points, config.training.num_points, config.training.num_held_out
    )
    data, held_out = subset(full, train_index), subset(full, held_out_index)
    files, fit_s = {}, {}
    for name, cfg in configs.items():
        digest = hashlib.sha256(config_json(cfg).encode())
        digest.update(np.ascontiguousarray(data.train_x).tobytes())
        digest.update(np.ascontiguousarray(data.train_y).tobytes())
        path = (
            cache
            / f"{name.replace(' = ', '').replace(' ', '_')}-{digest.hexdigest()[:16]}.safetensors"
        )
        if not path.exists():
            start = time.perf_counter()
            model, _ = fit_forward(build_components(cfg), data)
            export_posterior(model, path, metadata={"fit_s": time.perf_counter() - start})
        files[name] = path
        fit_s[name] = float(load_posterior(path).metadata["user"]["fit_s"])
    return LargeDataFits(components, held_out, data.num_points, files, fit_s)


def accuracy(inducing: int, cache: Path) -> None:
    fits = large_data_fits(inducing, cache)
    components, held_out = fits.components, fits.held_out
    rollout = evaluation_reference_rollout(components)
    beta_half = _beta_half(components.config)
    checks = {}
    for name, path in fits.files.items():
        posterior = load_posterior(path)
        checks[name] = {
            set_name: PosteriorCheck.of(
                posterior, components.nominal, s.t, s.z_true, s.u, s.v_true, beta_half
            )
            for set_name, s in (("held-out block", held_out), ("evaluation rollout", rollout))
        }
    print(
        f"\naccuracy at N = {fits.num_points} (paper config, {', '.join(ACCURACY_OVERRIDES)}), "
        f"coverage of {beta_half:g} sigma"
    )
    print("| GP | fit [s] | set | mean RMSE | variance ratio (median, sparse / exact) | coverage |")
    print("|---|---|---|---|---|---|")
    for name, sets in checks.items():
        for set_name, check in sets.items():
            ratio = np.median(check.sigma**2 / checks["exact"][set_name].sigma ** 2)
            rmse = np.sqrt(np.mean((check.mean - check.v_true) ** 2))
            coverage = np.mean(np.abs(check.mean - check.v_true) <= beta_half * check.sigma)
            print(
                f"| {name} | {fits.fit_s[name]:.0f} | {set_name} | {rmse:.4f} | {ratio:.3f} "
                f"| {coverage:.1%} |"
            )


def tracking_config(config: ExperimentConfig) -> ExperimentConfig:
    """The paper config's grid with the controllers of :data:`TRACKING_CONTROLLERS` and the
    sensor-noise seed 0 only."""
    controllers = tuple(e for e in config.controllers if e.label in TRACKING_CONTROLLERS)
    evaluation = dataclasses.replace(config.evaluation, seeds=(0,))
    return dataclasses.replace(config, controllers=controllers, evaluation=evaluation)


def tracking(inducing: int, cache: Path) -> None:
    r"""Closed-loop rollouts of the evaluation grid with each GP (the pipeline's own tasks, in this
    process): mean :math:`|e|` per controller, bound setting, state feedback, :math:`\omega`."""
    fits = large_data_fits(inducing, cache)
    config = tracking_config(fits.components.config)
    specs = list(rollout_specs(config))
    errors: dict[tuple[str, bool, str, str], dict[float, float]] = {}
    wall_s = {}
    for name, path in fits.files.items():
        context = TaskContext(
            configs={(0, None): config_json(config)},
            panels={(None, feedback): PanelFiles("ekf", str(path), None)
                    for feedback in config.evaluation.state_feedback},
        )  # fmt: skip
        start = time.perf_counter()
        rows = [outcome.row for task in batches(specs) for outcome in run_batch(context, task)]
        wall_s[name] = time.perf_counter() - start
        for row in rows:
            gp = "-" if row["controller"] == "nominal_lqr" else name
            key = (row["state_feedback"], row["constrained"], row["controller"], gp)
            errors.setdefault(key, {})[row["omega"]] = row["mean_abs_error"]
    omegas = sorted({spec.omega for spec in specs})
    print(
        f"\ntracking at N = {fits.num_points}: mean |e| (EKF-target GPs in both panels, "
        f"EKF noise seed 0); rollouts: "
        + ", ".join(f"{name} {len(specs)} in {s:.0f} s" for name, s in wall_s.items())
    )
    print(
        "| feedback | bound | controller | GP | "
        + " | ".join(f"w = {w:g}" for w in omegas)
        + " | mean |\n|---|---|---|---|"
        + "---|" * (len(omegas) + 1)
    )
    for (feedback, constrained, controller, gp), by_omega in sorted(
        errors.items(), key=lambda item: (item[0][0], item[0][1])
    ):
        values = [by_omega[w] for w in omegas]
        cells = " | ".join(f"{v:.4f}" for v in values)
        bound = "+-15 deg" if constrained else "none"
        print(f"| {feedback} | {bound} | {controller} | {gp} | {cells} | {np.mean(values):.4f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parts = ["per-step", "training", "accuracy", "tracking"]
    parser.add_argument("--part", choices=parts, action="append")
    parser.add_argument("--exact-sizes", type=int, nargs="+", default=[250, 1000, 4000])
    parser.add_argument("--inducing", type=int, nargs="+", default=[128, 256, 512])
    parser.add_argument("--train-sizes", type=int, nargs="+", default=[100_000])
    parser.add_argument("--repeats", type=int, default=2000)
    parser.add_argument(
        "--cache", type=Path, help="directory for the N = 2000 fits (reused by a re-run)"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        cache = args.cache or Path(tmp)
        cache.mkdir(parents=True, exist_ok=True)
        runs = {
            "per-step": lambda: per_step(args.exact_sizes, args.inducing, args.repeats),
            "training": lambda: training(args.train_sizes),
            "accuracy": lambda: accuracy(256, cache),
            "tracking": lambda: tracking(256, cache),
        }
        with threadpool_limits(limits=1):
            for part in args.part or parts:
                print(f"\n[{part}] load average (1, 5, 15 min) at start: {os.getloadavg()}")
                start = time.perf_counter()
                runs[part]()
                print(f"[{part}] wall time {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
