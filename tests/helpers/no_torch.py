"""Run a snippet in a fresh interpreter in which importing torch fails, and return its JSON output."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from typing import Any

_BLOCK_TORCH = """
import json, sys

class BlockTorch:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ImportError("torch is blocked in this test")
        return None

sys.meta_path.insert(0, BlockTorch())
"""
_CHECK = """
assert "torch" not in sys.modules and "gpytorch" not in sys.modules
print(json.dumps(result))
"""


def run_without_torch(code: str) -> Any:
    """Run ``code`` (which sets ``result`` to JSON-serialisable data) with torch blocked; assert
    that neither torch nor gpytorch was imported and return ``result``."""
    script = _BLOCK_TORCH + textwrap.dedent(code) + _CHECK
    completed = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, check=False
    )
    assert completed.returncode == 0, completed.stderr
    return json.loads(completed.stdout)
