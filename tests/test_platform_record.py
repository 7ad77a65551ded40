"""The platform block of a run: the CPU read from /proc/cpuinfo text, torch's CPU capability
only when torch is loaded (the record never imports it), and the numeric environment."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from flatgp_torch.platform_record import cpu_description, platform_record

REPO = Path(__file__).resolve().parents[1]

X86 = """processor\t: 0
vendor_id\t: AuthenticAMD
model name\t: AMD EPYC 9B14
flags\t\t: fpu sse4_2 avx avx2 fma avx512f avx512dq
processor\t: 1
model name\t: AMD EPYC 9B14
flags\t\t: fpu sse4_2
"""
ARM = """processor\t: 0
BogoMIPS\t: 50.00
Features\t: fp asimd evtstrm aes sve
"""


def test_the_cpu_model_and_its_vector_extensions_are_read_from_cpuinfo() -> None:
    assert cpu_description(X86) == ("AMD EPYC 9B14", ["sse4_2", "avx", "avx2", "fma", "avx512f"])
    assert cpu_description(ARM) == (None, ["asimd", "sve"])
    assert cpu_description("") == (None, None)


def _record_in_fresh_process(code: str, **env: str) -> dict:
    script = f"import json\n{code}\nfrom flatgp_torch.platform_record import platform_record\n"
    script += "print(json.dumps(platform_record()))"
    environment = {"PATH": "/usr/bin:/bin", **env}
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=REPO, env=environment, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_torch_is_recorded_only_when_loaded_and_never_imported() -> None:
    without = _record_in_fresh_process("import sys")
    assert "torch" not in without and "torch_cpu_capability" not in without
    with_torch = _record_in_fresh_process(
        "import torch\ncapability = torch.backends.cpu.get_cpu_capability()"
    )
    import torch

    assert with_torch["torch"] == torch.__version__
    assert with_torch["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    forced = _record_in_fresh_process("import torch", ATEN_CPU_CAPABILITY="default")
    assert forced["torch_cpu_capability"] == "DEFAULT"
    assert forced["environment"] == {"ATEN_CPU_CAPABILITY": "default"}


def test_the_record_names_the_libraries_of_this_process() -> None:
    import numpy as np
    import scipy

    record = platform_record()
    assert record["numpy"] == np.__version__ and record["scipy"] == scipy.__version__
    assert record["python"] == ".".join(map(str, sys.version_info[:3]))
    json.dumps(record)  # a JSON block of run.json and summary.json
