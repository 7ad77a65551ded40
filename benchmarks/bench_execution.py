"""Wall time of a grid of closed-loop rollouts run by ``flatgp_torch.execution.run_tasks``.

Grid: ``--rollouts`` independent rollouts (noise seeds 0..N-1) of the paper setting of
``bench_simulation.py``: the 1-D quadrotor (true parameters) under the nominal
feedback-linearising LQR (Q = diag(20, 15, 5), R = 0.1), 10 s of ``0.2 sin(0.5 t)``,
control/sensor/EKF at 100 Hz, RK4 at 1 kHz, position measured with noise std 1e-3.

Timed (median over ``--repeats``, each a whole ``run_tasks`` call, pool start included):

* ``workers=1`` (in-process, no pool) and ``workers=2`` on the local process pool, once
  with a pool started by the call (a cold start: two fresh interpreters importing the
  simulation stack) and once on a :class:`~flatgp_torch.execution.ProcessPool` started
  beforehand (what a pipeline that opens one pool per run pays per call); the speed-up is
  the ratio to ``workers=1``;
* ``backend="ray"`` with 2 workers, once starting and stopping a local Ray runtime inside the
  call (what a one-off run pays) and once on a runtime started beforehand (what each call
  pays on a running cluster); the overhead is relative to the local pool;
* the pool's fixed cost: the same calls on ``--rollouts`` trivial tasks;
* the CPU time of the rollouts themselves, measured inside each task: when other jobs share
  the cores, the wall times stretch and this is what stays comparable. From it, the speed-up
  two free cores would give: serial task CPU / (parallel task CPU / 2 + fixed cost).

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
from flatgp_torch.execution import ProcessPool, run_tasks, usable_cores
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


def timed_rollout(seed: int) -> tuple[Rollout, float]:
    """:func:`paper_rollout` and the CPU time it took in its process."""
    start = time.process_time()
    rollout = paper_rollout(seed)
    return rollout, time.process_time() - start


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

    def grid(**kwargs: Any) -> Callable[[], list[tuple[Rollout, float]]]:
        return lambda: run_tasks(timed_rollout, seeds, progress=False, **kwargs)

    def trivial(**kwargs: Any) -> Callable[[], list[int]]:
        return lambda: run_tasks(abs, seeds, progress=False, **kwargs)

    serial_s, serial = _median_seconds(grid(workers=1), args.repeats)
    expected = [_fingerprint(r) for r, _ in serial]
    timings, fixed_s = {"local, 1 worker": serial_s}, {}
    cpu_s = {"local, 1 worker": sum(cpu for _, cpu in serial)}

    def measure(name: str, **kwargs: Any) -> None:
        fixed_s[name] = _median_seconds(trivial(**kwargs), args.repeats)[0]
        timings[name], rollouts = _median_seconds(grid(**kwargs), args.repeats)
        assert [_fingerprint(r) for r, _ in rollouts] == expected, f"{name}: rows differ"
        cpu_s[name] = sum(cpu for _, cpu in rollouts)

    measure("local, 2 workers, pool started in the call", workers=2)
    with ProcessPool(2) as pool:
        measure("local, 2 workers, pool already running", pool=pool.start())
    if not args.no_ray:
        import ray

        measure("ray, 2 workers, runtime started in the call", workers=2, backend="ray")
        ray.init(num_cpus=2, include_dashboard=False, configure_logging=False)
        measure("ray, 2 workers, runtime already running", workers=2, backend="ray")
        ray.shutdown()

    print(f"\n{args.rollouts} rollouts of {DURATION:g} s, median of {args.repeats} runs")
    print("(task CPU: the rollouts' CPU time summed over tasks, last run; on a contended machine")
    print(" wall >> task CPU / workers, and the wall speed-up says little about the backend)")
    header = f"{'run':46s} {'wall [s]':>9s} {'speed-up':>9s} {'fixed cost [s]':>15s}"
    print(f"{header} {'task CPU [s]':>13s}")
    for name, seconds in timings.items():
        cost = f"{fixed_s[name]:15.2f}" if name in fixed_s else f"{'-':>15s}"
        print(f"{name:46s} {seconds:9.2f} {serial_s / seconds:8.2f}x {cost} {cpu_s[name]:13.2f}")
    for name in [name for name in timings if name in fixed_s]:
        bound = cpu_s["local, 1 worker"] / (cpu_s[name] / 2 + fixed_s[name])
        print(
            f"speed-up if the 2 cores were free, {name}: {bound:.2f}x (task CPU / 2 + fixed cost)"
        )
    for kind in ("started in the call", "already running"):
        local, remote = (
            timings[f"local, 2 workers, pool {kind}"],
            timings.get(f"ray, 2 workers, runtime {kind}"),
        )
        if remote is not None:
            print(
                f"Ray overhead over local processes, {kind}: {remote - local:+.2f} s "
                f"({100 * (remote / local - 1):+.0f}%)"
            )
    print(f"all runs equal the serial rollouts bit for bit; load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
