r"""The paper run end to end (train + evaluate) over training seeds, and its execution costs.

Runs ``configs/quadrotor_1d.yaml`` (5 training seeds x 3 noise seeds) as a user would, through
the CLI entry points, into a temporary runs root:

1. train + evaluate with ``execution.workers = auto`` (wall time of each);
2. evaluate the same posteriors with 1 and with 2 workers (speed-up of 2 over 1);
3. evaluate with ``execution.backend = ray`` and 2 workers (overhead against local 2 workers),
   if ray is installed.

It prints the wall times, the machine's load average before and after, and whether the rows
of every evaluation are identical (apart from the wall-clock step times). BLAS threads are
pinned to one by the execution layer. Usage::

    OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 \
        python benchmarks/bench_paper_run.py [--skip-ray] [--set KEY=VALUE ...]
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from flatgp_torch.cli import evaluate_main, train_main  # noqa: E402
from flatgp_torch.report.results import read_results  # noqa: E402

CONFIG = REPO / "configs" / "quadrotor_1d.yaml"
WALL_CLOCK = ("step_time_median_s", "step_time_mean_s", "step_time_std_s", "step_time_p99_s")


def _timed(main, argv: list[str]) -> float:
    start = time.perf_counter()
    code = main(argv)
    if code != 0:
        raise SystemExit(f"{main.__name__} {' '.join(argv)} exited with {code}")
    return time.perf_counter() - start


def _rows(run: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in WALL_CLOCK} for r in read_results(run)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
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
        root = args.runs_root or scratch
        common = [str(CONFIG), "--set", f"output.runs_root={root}"]
        common += [f"--set={o}" for o in args.overrides]
        train = _timed(train_main, [*common, "--set", "execution.workers=auto"])
        out = Path(root) / "auto"
        evaluate = _timed(
            evaluate_main, [*common, "--set", "execution.workers=auto", "--out", str(out)]
        )
        print(f"workers auto: train {train:.1f} s + evaluate {evaluate:.1f} s = "
              f"{train + evaluate:.1f} s")  # fmt: skip
        compare = [*common, *(f"--set={o}" for o in args.compare)]
        times = {}
        for workers in (1, 2):
            run = Path(root) / f"w{workers}"
            argv = [*compare, "--set", f"execution.workers={workers}", "--out", str(run)]
            times[workers] = _timed(evaluate_main, argv)
        same = _rows(Path(root) / "w1") == _rows(Path(root) / "w2")
        if not args.compare:
            same = same and _rows(Path(root) / "w1") == _rows(out)
        print(f"evaluate: 1 worker {times[1]:.1f} s, 2 workers {times[2]:.1f} s, speed-up "
              f"{times[1] / times[2]:.2f}x; rows identical: {same}")  # fmt: skip
        if not args.skip_ray and importlib.util.find_spec("ray") is not None:
            run = Path(root) / "ray"
            argv = [*compare, "--set", "execution.workers=2", "--set", "execution.backend=ray"]
            ray_time = _timed(evaluate_main, [*argv, "--out", str(run)])
            print(f"evaluate on ray (2 workers): {ray_time:.1f} s, overhead "
                  f"{ray_time - times[2]:+.1f} s over local 2 workers; rows identical: "
                  f"{_rows(run) == _rows(Path(root) / 'w1')}")  # fmt: skip
        report = (out / "report.md").read_text(encoding="utf-8")
        Path(tempfile.gettempdir(), "bench_paper_run_report.md").write_text(report)
        print(
            f"report of the workers-auto run copied to {tempfile.gettempdir()}/bench_paper_run_report.md"
        )
    print(f"load average after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
