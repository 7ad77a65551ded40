"""Every benchmark script imports: the library names it uses still exist.

The benchmarks are not run by the suite (they time things on an idle machine), so a renamed or
moved function would otherwise break them silently. One subprocess imports every script as a
module (its ``main`` is guarded by ``__name__ == "__main__"`` and does not run).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

BENCHMARKS = sorted((Path(__file__).resolve().parents[1] / "benchmarks").glob("bench_*.py"))

IMPORT_ALL = """
import importlib.util, sys
for path in sys.argv[1:]:
    spec = importlib.util.spec_from_file_location("benchmark_" + path.rsplit("/", 1)[-1][:-3], path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert callable(getattr(module, "main", None)), path + ": no main()"
"""


def test_every_benchmark_script_imports() -> None:
    assert len(BENCHMARKS) >= 10
    for path in BENCHMARKS:
        assert '__name__ == "__main__"' in path.read_text(encoding="utf-8"), path
    result = subprocess.run(
        [sys.executable, "-c", IMPORT_ALL, *map(str, BENCHMARKS)],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert result.returncode == 0, result.stderr[-2000:]
