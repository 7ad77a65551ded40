r"""The paper run end to end (train + evaluate of both configs) and its execution costs.

Runs ``configs/quadrotor_1d.yaml`` and ``configs/quadrotor_1d_drag3.yaml`` (5 training seeds x
3 noise seeds each) as a user would, through the CLI entry points, into a temporary runs root:

1. the paper run: train + evaluate of each config with ``execution.workers = auto``; per
   command its wall time and its CPU time (this process and its worker processes), and the
   total wall time of the four commands against the 5-minute target of issues 9 and 10;
2. (unless ``--skip-compare``) evaluate the first config's posteriors with 1 and with 2
   workers (speed-up of 2 over 1);
3. evaluate with ``execution.backend = ray`` and 2 workers (overhead against local 2 workers),
   if ray is installed and not ``--skip-ray``.

It prints the machine's load average before and after, and whether the rows of every
evaluation are identical (apart from the wall-clock step times). BLAS threads are pinned to
one by the execution layer. The one command that measures the paper run alone::

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 \
        python benchmarks/bench_paper_run.py --skip-compare

(``--configs`` picks other configs, ``--set KEY=VALUE`` overrides every command, and
``--compare-set`` only the 1-worker / 2-worker / Ray evaluations.)
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from flatgp_torch.cli import evaluate_main, train_main  # noqa: E402
from flatgp_torch.report.results import STEP_TIME_KEYS, read_results  # noqa: E402

CONFIGS = ("configs/quadrotor_1d.yaml", "configs/quadrotor_1d_drag3.yaml")
WALL_CLOCK = STEP_TIME_KEYS
TARGET_S = 300.0


def _cpu_seconds() -> float:
    """User + system CPU time of this process and of its finished children (the workers)."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _measured(main, argv: list[str]) -> tuple[float, float]:
    """Wall and CPU seconds of ``main(argv)``."""
    start, cpu = time.perf_counter(), _cpu_seconds()
    code = main(argv)
    if code != 0:
        raise SystemExit(f"{main.__name__} {' '.join(argv)} exited with {code}")
    return time.perf_counter() - start, _cpu_seconds() - cpu


def _timed(main, argv: list[str]) -> float:
    return _measured(main, argv)[0]


def _rows(run: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in WALL_CLOCK} for r in read_results(run)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS))
    parser.add_argument("--skip-compare", action="store_true", help="only the paper run")
    parser.add_argument("--skip-ray", action="store_true")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument(
        "--compare-set",
        dest="compare",
        action="append",
        default=[],
        help="overrides of the 1-worker / 2-worker / Ray evaluations only (a smaller grid)",
    )
    parser.add_argument("--runs-root", help="keep the runs here (default: a temporary directory)")
    args = parser.parse_args()
    print(f"load average before: {os.getloadavg()}  usable cores: {len(os.sched_getaffinity(0))}")
    with tempfile.TemporaryDirectory() as scratch:
        root = Path(args.runs_root or scratch)
        overrides = [f"--set={o}" for o in args.overrides]
        stages: list[tuple[str, float, float]] = []
        for position, config in enumerate(args.configs):
            common = [str(REPO / config), "--set", f"output.runs_root={root}", *overrides]
            common += ["--set", "execution.workers=auto"]
            trained = root / f"train-{position}"
            wall, cpu = _measured(train_main, [*common, "--out", str(trained)])
            stages.append((f"train {config}", wall, cpu))
            argv = [*common, "--posterior", str(trained / "posterior.safetensors")]
            wall, cpu = _measured(evaluate_main, [*argv, "--out", str(root / f"auto-{position}")])
            stages.append((f"evaluate {config}", wall, cpu))
        print(f"paper run (workers auto), load average now {os.getloadavg()}:")
        for name, wall, cpu in stages:
            print(f"  {name:<50} wall {wall:7.1f} s   CPU {cpu:7.1f} s")
        total = sum(wall for _, wall, _ in stages)
        print(f"  {'total':<50} wall {total:7.1f} s   CPU {sum(c for *_, c in stages):7.1f} s"
              f"   target <= {TARGET_S:.0f} s: {'met' if total <= TARGET_S else 'not met'}")  # fmt: skip
        if not args.skip_compare:
            _compare(args, root, overrides)
        report = (root / "auto-0" / "report.md").read_text(encoding="utf-8")
        Path(tempfile.gettempdir(), "bench_paper_run_report.md").write_text(report)
        print(
            f"report of the workers-auto run copied to {tempfile.gettempdir()}/bench_paper_run_report.md"
        )
    print(f"load average after: {os.getloadavg()}")


def _compare(args: argparse.Namespace, root: Path, overrides: list[str]) -> None:
    """1 vs 2 workers, and Ray, on the first config's posteriors."""
    config = args.configs[0]
    posterior = root / "train-0" / "posterior.safetensors"
    compare = [str(REPO / config), "--set", f"output.runs_root={root}", *overrides]
    compare += ["--posterior", str(posterior), *(f"--set={o}" for o in args.compare)]
    times = {}
    for workers in (1, 2):
        run = root / f"w{workers}"
        argv = [*compare, "--set", f"execution.workers={workers}", "--out", str(run)]
        times[workers] = _measured(evaluate_main, argv)
    same = _rows(root / "w1") == _rows(root / "w2")
    if not args.compare:
        same = same and _rows(root / "w1") == _rows(root / "auto-0")
    (w1, c1), (w2, c2) = times[1], times[2]
    print(f"evaluate {config}: 1 worker {w1:.1f} s (CPU {c1:.1f} s), 2 workers {w2:.1f} s "
          f"(CPU {c2:.1f} s), speed-up {w1 / w2:.2f}x; rows identical: {same}; "
          f"load average {os.getloadavg()}")  # fmt: skip
    if not args.skip_ray and importlib.util.find_spec("ray") is not None:
        run = root / "ray"
        argv = [*compare, "--set", "execution.workers=2", "--set", "execution.backend=ray"]
        ray_time = _timed(evaluate_main, [*argv, "--out", str(run)])
        print(f"evaluate on ray (2 workers): {ray_time:.1f} s, overhead "
              f"{ray_time - w2:+.1f} s over local 2 workers; rows identical: "
              f"{_rows(run) == _rows(root / 'w1')}")  # fmt: skip


if __name__ == "__main__":
    main()
