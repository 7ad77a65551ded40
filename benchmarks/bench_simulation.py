"""Wall time of closed-loop rollouts with the flat-state EKF in the loop.

Paper setting: the 1-D quadrotor (true parameters) under the nominal feedback-linearising LQR
(Q = diag(20, 15, 5), R = 0.1), 10 s of ``0.2 sin(0.5 t)``, control/sensor/EKF at 100 Hz,
RK4 at 1 kHz, position measured with noise std 1e-3. Timed:

* one rollout with ``simulate`` (median over ``--repeats``),
* a batch of ``--batch-size`` independent rollouts (seeds 0..B-1), once with ``simulate_batch``
  (plant integrated for the whole batch in one array) and once as a Python loop of
  ``simulate`` (medians over ``--batch-repeats``),
* one EKF ``predict`` + ``update`` step (median over the 1000 steps of a rollout): of the
  filterpy-based ``FlatStateEKF`` (the offline ``run``) and of the ``BatchFlatStateEKF`` the
  simulator steps, for one rollout and for ``--batch-size`` rollouts (then per rollout),
* one RK4 step of one rollout's plant, three ways: on Python floats (what ``simulate`` does),
  on its state components as 1-element arrays (what ``simulate_batch`` does per component),
  and on the whole ``(1, state_dim)`` array through ``plant.dynamics`` (the simulator before
  the float path; median of ``--repeats`` blocks of 2000 steps),
* one call of each flat map on one state, as the loop makes them every control step (the
  simulator's ``state_to_flat`` and ``flat_input`` on ``(1, n)`` rows, the controller's
  ``inverse`` and the GP prior mean's ``alpha``/``beta``; median of ``--repeats`` blocks of
  2000 calls).

BLAS is pinned to one thread (per-step work on small matrices). Run:
``python benchmarks/bench_simulation.py [--repeats 7] [--batch-size 100] [--batch-repeats 3]``.
"""

from __future__ import annotations

import argparse
import statistics
import time
import timeit
from collections.abc import Callable
from functools import partial

import numpy as np
from threadpoolctl import threadpool_limits

from flatgp_torch._array import SCALAR_MATH
from flatgp_torch.batch_estimation import BatchFlatStateEKF
from flatgp_torch.control.clf import lqr_clf
from flatgp_torch.control.controllers import NominalLQR
from flatgp_torch.estimation import FlatStateEKF
from flatgp_torch.references import make_reference
from flatgp_torch.sensors import make_sensor
from flatgp_torch.simulation import rk4_step, simulate, simulate_batch
from flatgp_torch.systems import FlatSystem, make_system

DURATION, CONTROL_DT, SIM_DT = 10.0, 0.01, 0.001
PROCESS_NOISE = 10.0
P0 = np.diag([1e-4, 1e-4, 1e-2, 100.0])


def _median_seconds(run: Callable[[], object], repeats: int) -> tuple[float, list[float]]:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return statistics.median(times), times


def _rk4_step_costs(plant: FlatSystem, repeats: int, steps: int = 2000) -> dict[str, float]:
    """Median seconds per RK4 step of one state: floats, component arrays, whole array."""
    x = plant.flat_to_state(np.full((1, plant.flat_order), 0.1))
    dt, u = SIM_DT, np.array([0.1])

    def floats() -> object:
        state, field = x[0].tolist(), partial(plant.vector_field, SCALAR_MATH)
        for _ in range(steps):
            state = rk4_step(field, state, 0.1, dt)
        return state

    def components() -> object:
        state, field = list(x.T), partial(plant.vector_field, np)
        for _ in range(steps):
            state = rk4_step(field, state, u, dt)
        return state

    def whole_array() -> object:
        state = x
        for _ in range(steps):
            k1 = plant.dynamics(state, u)
            k2 = plant.dynamics(state + 0.5 * dt * k1, u)
            k3 = plant.dynamics(state + 0.5 * dt * k2, u)
            k4 = plant.dynamics(state + dt * k3, u)
            state = state + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return state

    return {
        label: _median_seconds(run, repeats)[0] / steps
        for label, run in (
            ("floats (`simulate`)", floats),
            ("component arrays (`simulate_batch`, B = 1)", components),
            ("whole array via `dynamics` (before)", whole_array),
        )
    }


def _flat_map_costs(system: FlatSystem, repeats: int, calls: int = 2000) -> dict[str, float]:
    """Median seconds per call of each flat map on one state, with the loop's shapes."""
    z = np.full(system.flat_order, 0.1)
    x_row, z_row, u_row = system.flat_to_state(z)[None], z[None], np.array([0.2])
    cases = {
        "`state_to_flat(x (1, d))`": lambda: system.state_to_flat(x_row),
        "`flat_to_state(z (n,))`": lambda: system.flat_to_state(z),
        "`flat_input(z (1, n), u (1,))`": lambda: system.flat_input(z_row, u_row),
        "`inverse(z (n,), v)`": lambda: system.inverse(z, 0.3),
        "`alpha(z (1, n))`": lambda: system.alpha(z_row),
        "`beta(z (1, n))`": lambda: system.beta(z_row),
    }
    return {
        label: statistics.median(timeit.repeat(call, number=calls, repeat=repeats)) / calls
        for label, call in cases.items()
    }


def _batch_ekf_step(make: Callable[[], FlatStateEKF], measurements: np.ndarray, size: int) -> float:
    """Median seconds of one ``predict`` + ``update`` of ``size`` batched filters (all rows
    given one rollout's measurements)."""
    batch = BatchFlatStateEKF([make() for _ in range(size)])
    steps = []
    for y in measurements:
        rows = np.broadcast_to(y, (size, y.shape[0]))
        start = time.perf_counter()
        batch.predict()
        batch.update(rows)
        steps.append(time.perf_counter() - start)
    return statistics.median(steps)


def _print_table(title: str, costs: dict[str, dict[str, float]]) -> None:
    labels = list(next(iter(costs.values())))
    print(f"| {title} | " + " | ".join(costs) + " |")
    print("|---" * (len(costs) + 1) + "|")
    for label in labels:
        cells = " | ".join(f"{1e6 * per_system[label]:.1f} us" for per_system in costs.values())
        print(f"| {label} | {cells} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7, help="single-rollout repetitions")
    parser.add_argument("--batch-size", type=int, default=100, help="rollouts per batch")
    parser.add_argument("--batch-repeats", type=int, default=3, help="batch repetitions")
    args = parser.parse_args()

    plant = make_system("quadrotor_1d")
    nominal = make_system("quadrotor_1d", variant="nominal")
    reference = make_reference({"kind": "sin", "amplitude": 0.2, "omega": 0.5})
    sensor = make_sensor({"kind": "flat_state", "indices": [0], "noise_std": 1e-3}, plant)
    controller = NominalLQR(nominal, lqr_clf(3, np.diag([20.0, 15.0, 5.0]), 0.1))
    timing = {"duration": DURATION, "control_dt": CONTROL_DT, "sim_dt": SIM_DT}

    def ekf() -> FlatStateEKF:
        return FlatStateEKF(3, CONTROL_DT, sensor, process_noise=PROCESS_NOISE, P0=P0)

    def one() -> object:
        return simulate(plant, controller, reference, **timing, sensor=sensor, estimator=ekf())

    def batched() -> object:
        estimators = [ekf() for _ in range(args.batch_size)]
        return simulate_batch(
            plant, controller, reference, **timing, sensor=sensor, estimators=estimators
        )

    def looped() -> object:
        return [
            simulate(plant, controller, reference, **timing, sensor=sensor, estimator=ekf(), seed=i)
            for i in range(args.batch_size)
        ]

    with threadpool_limits(limits=1):
        rollout = one()  # warm-up, and the accuracy figure below
        single, _ = _median_seconds(one, args.repeats)
        batch, _ = _median_seconds(batched, args.batch_repeats)
        loop, _ = _median_seconds(looped, args.batch_repeats)

        filt = ekf()
        steps = []
        for y in rollout.measurements:
            start = time.perf_counter()
            filt.predict()
            filt.update(y)
            steps.append(time.perf_counter() - start)
        ekf_step = statistics.median(steps)
        batch_ekf_steps = {
            size: _batch_ekf_step(ekf, rollout.measurements, size) for size in (1, args.batch_size)
        }
        names = ("quadrotor_1d", "pendulum", "flexible_joint")
        rk4_costs = {name: _rk4_step_costs(make_system(name), args.repeats) for name in names}
        map_costs = {name: _flat_map_costs(make_system(name), args.repeats) for name in names}

    control_steps = round(DURATION / CONTROL_DT)
    rmse_y = float(np.sqrt(np.mean((rollout.z_true[:, 0] - rollout.z_ref[:, 0]) ** 2)))
    print(
        f"quadrotor_1d, {DURATION:g} s at {1 / CONTROL_DT:g} Hz control, RK4 at {1 / SIM_DT:g} Hz,"
    )
    print(f"EKF in the loop (q = {PROCESS_NOISE:g}); BLAS pinned to 1 thread\n")
    print("| case | median wall time | per rollout | per control step |")
    print("|---|---|---|---|")
    print(
        f"| 1 rollout, `simulate` | {single:.3f} s | {single:.3f} s | {1e6 * single / control_steps:.0f} us |"
    )
    for label, value in (
        (f"{args.batch_size} rollouts, `simulate_batch`", batch),
        (f"{args.batch_size} rollouts, loop of `simulate`", loop),
    ):
        per = value / args.batch_size
        print(f"| {label} | {value:.2f} s | {per:.3f} s | {1e6 * per / control_steps:.0f} us |")
    print(f"| EKF predict + update (filterpy `FlatStateEKF`) | | | {1e6 * ekf_step:.1f} us |")
    for size, seconds in batch_ekf_steps.items():
        print(
            f"| `BatchFlatStateEKF` predict + update, {size} rollout{'s' * (size > 1)} "
            f"| | | {1e6 * seconds / size:.1f} us |"
        )
    print(
        f"\nloop / batch = {loop / batch:.2f}; tracking RMSE of y in the timed rollout: {rmse_y:.4f}"
    )
    print(f"repeats: single {args.repeats}, batch {args.batch_repeats}\n")
    _print_table("one RK4 step of one rollout", rk4_costs)
    labels = list(next(iter(rk4_costs.values())))
    before = labels[-1]
    ratios = ", ".join(
        f"{name} {costs[before] / costs[labels[0]]:.1f}x" for name, costs in rk4_costs.items()
    )
    print(f"\nwhole array / floats: {ratios}\n")
    _print_table("one flat-map call on one state", map_costs)


if __name__ == "__main__":
    main()
