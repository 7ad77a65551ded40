r"""Per-step cost of the robust LQR of [5]: inverse-GP posterior with its v-derivative, plus the bound.

Run: ``python benchmarks/bench_robust.py`` (``--num-train 250 --repeats 5000``), and
``python benchmarks/bench_robust.py --errors-in-variables configs/quadrotor_1d.yaml`` for the
errors-in-variables measurement (about a minute).

Rows (median and 99th percentile of the wall time per call, interleaved so that a change of load
hits all alike, BLAS pinned to one thread):

* ``decision``: :meth:`InversePosterior.predict` at one ``(z, v)`` and :func:`ratio_bound` with
  the authors' arguments (``0, 1 + dmu/dv, sigma, std(dg/dv), 0``, ``p = sqrt(1 - 0.05)``);
* ``posterior``, ``bound``: the two parts alone;
* ``trsv``: one ``scipy.linalg.solve_triangular`` of the same size with one right-hand side
  (numpy itself has no triangular solve), the floor of any exact GP variance query;
* ``socp_exact``, ``socp_cvxpy``: the SOCP filter's decision at the same N, the forward
  posterior's ``affine_form(z)`` (a ``ControlAffineGP`` exported and loaded) and
  ``solve_filter`` with ``method="exact"`` / ``"clarabel"`` (cvxpy + Clarabel), input bounds
  +-15 deg.

The posterior is built from a random training set with the SE-ARD kernel; its cost does not
depend on the data.

**Errors in variables** (``--errors-in-variables CONFIG``): the config's training run (its
reference, sensor, EKF, seed and training split), then two inverse GPs fitted with the config's
optimiser settings, one on the simulator's exact ``(z, v)`` and one on the EKF's ``(z_hat, v_hat)``;
each is evaluated along every evaluation reference (``z_ref(t), v_ref(t)``, the config's duration
and control period). Printed: the denominator :math:`1 + \partial\mu/\partial v` of the bound
(median, 5 % and 95 % quantiles, fraction <= 0), its truth :math:`\hat\beta(z)/\beta(z)` (the
exact :math:`g = \hat\psi(z, \psi^{-1}(z, v)) - v` has :math:`1 + \partial g/\partial v =
\hat\beta/\beta`), the median latent :math:`\sigma` and the noise std :math:`\sigma_n`, and
the median bound :math:`c` with its fraction of steps at the cap, for the latent :math:`\sigma^2`
and for :math:`\sigma^2 + \sigma_n^2` (the authors' ``gp.predict`` includes the noise).
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from scipy.linalg import solve_triangular
from threadpoolctl import threadpool_limits

from flatgp_torch.control.ratio_bound import ratio_bound
from flatgp_torch.control.socp import solve_filter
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


def make_forward_posterior(num_train: int, rng: np.random.Generator, directory: str):
    """A ``ControlAffineGP`` on a random training set, exported and loaded (numpy runtime)."""
    import torch

    from flatgp_torch.gp.export import export_posterior
    from flatgp_torch.gp.model import ControlAffineGP
    from flatgp_torch.gp.posterior import load_posterior

    x = rng.uniform(-2.0, 2.0, (num_train, STATE_DIM + 1))
    y = np.sin(x[:, 0]) + (1.5 + np.cos(x[:, 1])) * x[:, -1] + 0.05 * rng.standard_normal(num_train)
    model = ControlAffineGP(torch.from_numpy(x), torch.from_numpy(y)).eval()
    return load_posterior(export_posterior(model, Path(directory) / "forward.safetensors"))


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


def fitted_inverse_posterior(config, z: np.ndarray, u: np.ndarray, v: np.ndarray, nominal):
    """An :class:`InverseGP` on ``(z, u, v)`` fitted with the config's ``gp`` optimiser settings."""
    import torch

    from flatgp_torch.gp.fit import fit_gp
    from flatgp_torch.gp.inverse_model import InverseGP, inverse_posterior, inverse_training_set

    inputs, targets = inverse_training_set(z, u, v, nominal)
    model = InverseGP(torch.from_numpy(inputs), torch.from_numpy(targets)).double()
    fit_gp(
        model,
        iterations=config.gp.iterations,
        lr=config.gp.lr,
        restarts=config.gp.restarts,
        seed=config.training.seed,
        optimizer=config.gp.optimizer,
        progress=False,
    )
    return inverse_posterior(model)


def errors_in_variables(config_path: str) -> None:
    """Exact-data vs EKF-data inverse GP along the evaluation references (module docstring)."""
    from flatgp_torch.config import load_config
    from flatgp_torch.data import collect_training_data
    from flatgp_torch.gp.inverse_model import inverse_training_set
    from flatgp_torch.pipelines.components import build_components, reference_from_config
    from flatgp_torch.pipelines.train import split_indices

    config = load_config(config_path)
    components = build_components(config)
    training, nominal, plant = config.training, components.nominal, components.plant
    full = collect_training_data(
        plant,
        nominal,
        reference_from_config(training.reference, "training.reference"),
        components.sensor(),
        Q=np.diag(config.lqr.Q),
        R=config.lqr.R,
        control_dt=training.control_dt,
        sim_dt=training.sim_dt,
        process_noise=config.ekf.process_noise,
        duration=training.duration,
        seed=training.seed,
        smooth=config.ekf.smooth,
        nominal_input=config.ekf.nominal_input,
    )
    keep, _ = split_indices(full.num_points, training.num_points, training.num_held_out)
    n = components.flat_order
    evaluation = config.evaluation
    t = np.arange(0.0, evaluation.duration, evaluation.control_dt)
    queries = [
        reference_from_config(
            {"kind": s.kind, "amplitude": s.amplitude, "omega": omega}, "evaluation"
        ).flat(t, n)
        for s in evaluation.scenarios
        for omega in s.omegas
    ]
    z_ref = np.concatenate([z for z, _ in queries])
    v_ref = np.concatenate([v for _, v in queries])
    truth = np.asarray(nominal.beta(z_ref) / plant.beta(z_ref), dtype=np.float64)
    print(f"{config_path}: {keep.size} training points, {v_ref.size} reference points")
    print(f"true 1 + dg/dv = beta_hat / beta: median {np.median(truth):.4f}")
    print(
        f"{'data':<6} {'target rmse':>11} {'median':>7} {'q05':>7} {'q95':>7} {'<= 0':>6} "
        f"{'sigma':>7} {'noise sd':>8} {'c':>8} {'capped':>6} {'c +noise':>8} {'capped':>6}"
    )
    with threadpool_limits(limits=1):
        for label, z, v in (
            ("exact", full.z_true, full.v_true),
            ("ekf", full.z, full.v),
        ):
            posterior = fitted_inverse_posterior(config, z[keep], full.u[keep], v[keep], nominal)
            prediction = posterior.predict(z_ref, v_ref)
            slope = 1.0 + prediction.mean_derivative
            bounds, noisy_bounds = (
                [
                    ratio_bound(PROBABILITY, 0.0, y, math.sqrt(s2 + extra), math.sqrt(d2))
                    for y, s2, d2 in zip(
                        slope, prediction.variance, prediction.derivative_variance, strict=True
                    )
                ]
                for extra in (0.0, posterior.noise_variance)
            )
            _, exact_targets = inverse_training_set(full.z_true, full.u, full.v_true, nominal)
            _, targets = inverse_training_set(z, full.u, v, nominal)
            rmse = float(np.sqrt(np.mean((targets - exact_targets) ** 2)))
            print(
                f"{label:<6} {rmse:11.4f} {np.median(slope):7.3f} {np.quantile(slope, 0.05):7.3f} "
                f"{np.quantile(slope, 0.95):7.3f} {np.mean(slope <= 0):6.1%} "
                f"{np.median(np.sqrt(prediction.variance)):7.4f} "
                f"{math.sqrt(posterior.noise_variance):8.4f} "
                + " ".join(
                    f"{np.median([b.c for b in found]):8.4f} "
                    f"{np.mean([not b.attained for b in found]):6.1%}"
                    for found in (bounds, noisy_bounds)
                )
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-train", type=int, default=250)
    parser.add_argument("--repeats", type=int, default=5000)
    parser.add_argument("--errors-in-variables", metavar="CONFIG", default=None)
    args = parser.parse_args()
    if args.errors_in_variables is not None:
        errors_in_variables(args.errors_in_variables)
        return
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

    with tempfile.TemporaryDirectory() as directory:
        forward = make_forward_posterior(args.num_train, rng, directory)
    bound = math.radians(15.0)

    def socp(method: str) -> Callable[[], object]:
        def decide() -> object:
            q = query()
            c, sigma = forward.affine_form(q[:STATE_DIM])
            return solve_filter(
                c,
                sigma,
                v_des=q[-1],
                v_nom=c[0],
                w=q[0],
                h=q[1],
                u_min=-bound,
                u_max=bound,
                method=method,
            )

        return decide

    fns = {
        "decision": decision,
        "posterior": posterior_only,
        "bound": lambda: bound_of(fixed),
        "trsv": lambda: solve_triangular(factor, rhs, lower=True, check_finite=False),
        "socp_exact": socp("exact"),
        "socp_cvxpy": socp("clarabel"),
    }
    with threadpool_limits(limits=1):
        measured = timings(fns, args.repeats)
    floor = float(np.median(measured["trsv"]))
    print(f"N = {args.num_train}, {args.repeats} calls each, BLAS 1 thread")
    decision_median = float(np.median(measured["decision"]))
    print(f"{'row':<10} {'median us':>10} {'p99 us':>10} {'x trsv':>8} {'x decision':>10}")
    for name, values in measured.items():
        median, p99 = np.median(values), np.percentile(values, 99)
        print(
            f"{name:<10} {1e6 * median:10.1f} {1e6 * p99:10.1f} {median / floor:8.1f} "
            f"{median / decision_median:10.2f}"
        )


if __name__ == "__main__":
    main()
