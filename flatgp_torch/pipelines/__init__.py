"""Orchestration behind ``train.py`` and ``evaluate.py``.

* :mod:`flatgp_torch.pipelines.train` -- training run -> EKF (+ smoother) -> dataset -> GP fit
  -> exported posterior, summary and figures (imports torch);
* :mod:`flatgp_torch.pipelines.evaluate` -- every controller x scenario x input bounds x seed
  x state feedback on the true plant -> results and report (numpy only).

Their parts, numpy only: :mod:`~flatgp_torch.pipelines.components` (config -> runtime objects),
:mod:`~flatgp_torch.pipelines.collect` (the training experiment),
:mod:`~flatgp_torch.pipelines.provenance` (what the posterior file records about its
experiment), :mod:`~flatgp_torch.pipelines.memory` (the evaluation's memory estimate) and
:mod:`~flatgp_torch.pipelines.run_warnings` (warnings recorded in the summary and the report).

Each offers ``prepare_*`` (check all input, raise ``ValueError`` with one line, write nothing)
and ``run_*`` (execute inside a claimed :class:`~flatgp_torch.rundir.RunDirectory`). The
submodules are imported on first use, so that importing this package never imports torch.
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["evaluate", "train"]


def __getattr__(name: str) -> ModuleType:
    if name not in __all__:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    module = importlib.import_module(f"{__name__}.{name}")
    globals()[name] = module
    return module
