"""Wall time of a grid of closed-loop rollouts run by ``flatgp_torch.execution.run_tasks``.

Grid: ``--rollouts`` independent rollouts (noise seeds 0..N-1) of the paper setting of
``bench_simulation.py``: the 1-D quadrotor (true parameters) under the nominal
feedback-linearising LQR (Q = diag(20, 15, 5), R = 0.1), 10 s of ``0.2 sin(0.5 t)``,
control/sensor/EKF at 100 Hz, RK4 at 1 kHz, position measured with noise std 1e-3.

Timed (median over ``--repeats``, each a whole ``run_tasks`` call, pool start included):

* ``workers=1`` (in-process, no pool) and ``workers=2`` on the local process pool; the
  speed-up is their ratio;
* ``backend="ray"`` with 2 workers, once starting and stopping a local Ray runtime inside the
  call (what a one-off run pays) and once on a runtime started beforehand (what each call
  pays on a running cluster); the overhead is relative to the local pool;
* the pool's fixed cost: the same calls on ``--rollouts`` trivial tasks.

Every run's rollouts are checked equal bit for bit to the serial ones. The machine is shared,
so the load average before and after is printed with the numbers. Run:
``python benchmarks/bench_execution.py [--rollouts 16] [--repeats 3] [--no-ray]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from flatgp_torch.control.clf import lqr_clf
from flatgp_torch.control.controllers import NominalLQR
from flatgp_torch.estimation import FlatStateEKF
from flatgp_torch.execution import run_tasks, usable_cores
from flatgp_torch.references import make_reference
from flatgp_torch.sensors import make_sensor
from flatgp_torch.simulation import Rollout, simulate
from flatgp_torch.systems import make_system

DURATION, CONTROL_DT, SIM_DT = 10.0, 0.01, 0.001
PROCESS_NOISE = 10.0
P0 = np.diag([1e-4, 1e-4, 1e-2, 100.0])
WALL_CLOCK_DIAGNOSTICS = {"solve_time_s"}


def paper_rollout(seed: int) -> Rollout:
    """One rollout of the grid (the setting of the module docstring) with noise seed ``seed``."""
    plant = make_system("quadrotor_1d")
    nominal = make_system("quadrotor_1d", variant="nominal")
    controller = NominalLQR(nominal, lqr_clf(3, np.diag([20.0, 15.0, 5.0]), 0.1))
    reference = make_reference({"kind": "sin", "amplitude": 0.2, "omega": 0.5})
    sensor = make_sensor({"kind": "flat_state", "indices": [0], "noise_std": 1e-3}, plant)
    estimator = FlatStateEKF(3, CONTROL_DT, sensor, process_noise=PROCESS_NOISE, P0=P0)
    return simulate(
        plant,
        controller,
        reference,
        duration=DURATION,
        control_dt=CONTROL_DT,
        sim_dt=SIM_DT,
        sensor=sensor,
        estimator=estimator,
        seed=seed,
    )


def _fingerprint(rollout: Rollout) -> bytes:
    arrays = [rollout.x, rollout.u, rollout.z_hat, rollout.measurements, rollout.clf_condition]
    arrays += [
        value
        for key, value in sorted(rollout.diagnostics.items())
        if key not in WALL_CLOCK_DIAGNOSTICS and value.dtype != object
    ]
    return b"".join(np.ascontiguousarray(a).tobytes() for a in arrays)


def _median_seconds(run: Callable[[], Any], repeats: int) -> tuple[float, Any]:
    times, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = run()
        times.append(time.perf_counter() - start)
    return statistics.median(times), result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-ray", action="store_true", help="skip the Ray backend")
    args = parser.parse_args()
    seeds = list(range(args.rollouts))
    print(f"usable cores: {usable_cores()}, load average before: {os.getloadavg()}")

    def grid(**kwargs: Any) -> Callable[[], list[Rollout]]:
        return lambda: run_tasks(paper_rollout, seeds, progress=False, **kwargs)

    def trivial(**kwargs: Any) -> Callable[[], list[int]]:
        return lambda: run_tasks(abs, seeds, progress=False, **kwargs)

    serial_s, serial = _median_seconds(grid(workers=1), args.repeats)
    expected = [_fingerprint(r) for r in serial]
    timings = {"local, 1 worker": serial_s}
    runs = {"local, 2 workers": grid(workers=2)}
    fixed = {"local, 2 workers": trivial(workers=2)}
    ray = None
    if not args.no_ray:
        import ray

        runs["ray, 2 workers, runtime started in the call"] = grid(workers=2, backend="ray")
        fixed["ray, 2 workers, runtime started in the call"] = trivial(workers=2, backend="ray")
    for name, run in runs.items():
        seconds, rollouts = _median_seconds(run, args.repeats)
        assert [_fingerprint(r) for r in rollouts] == expected, f"{name}: rows differ"
        timings[name] = seconds
    if ray is not None:
        ray.init(num_cpus=2, include_dashboard=False, configure_logging=False)
        name = "ray, 2 workers, runtime already running"
        fixed[name] = trivial(workers=2, backend="ray")
        seconds, rollouts = _median_seconds(grid(workers=2, backend="ray"), args.repeats)
        assert [_fingerprint(r) for r in rollouts] == expected, f"{name}: rows differ"
        timings[name] = seconds
    fixed_s = {name: _median_seconds(run, args.repeats)[0] for name, run in fixed.items()}
    if ray is not None:
        ray.shutdown()

    print(f"\n{args.rollouts} rollouts of {DURATION:g} s, median of {args.repeats} runs")
    print(f"{'run':48s} {'wall [s]':>9s} {'speed-up':>9s} {'fixed cost [s]':>15s}")
    for name, seconds in timings.items():
        cost = f"{fixed_s[name]:15.2f}" if name in fixed_s else f"{'-':>15s}"
        print(f"{name:48s} {seconds:9.2f} {serial_s / seconds:9.2f}x {cost}")
    local = timings["local, 2 workers"]
    for name, seconds in timings.items():
        if name.startswith("ray"):
            print(
                f"overhead of {name} over the local pool: {seconds - local:+.2f} s "
                f"({100 * (seconds / local - 1):+.0f}%)"
            )
    print(f"all runs equal the serial rollouts bit for bit; load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
