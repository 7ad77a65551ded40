r"""Training seeds: one posterior set per ``training.seeds`` entry inside one training run.

Each seed trains one posterior per ``training.targets`` entry (and its inverse GP when a
controller needs it), named by :mod:`~flatgp_torch.pipelines.run_posteriors`. The first seed's
files lie at the top of the run directory, as for a single seed; every further seed ``s``
writes the same files into the subdirectory ``seed-<s>/``::

    <run>/posterior.safetensors              seed 0, main (first) targets, e.g. ekf
    <run>/posterior_exact.safetensors        seed 0, exact targets
    <run>/inverse_posterior[_exact].safetensors   seed 0, inverse GPs (robust LQR of [5])
    <run>/summary.json, dataset.npz, figures/     seed 0 (summary lists its posteriors)
    <run>/seed-1/posterior.safetensors, posterior_exact.safetensors, summary.json, ...

The top-level summary lists every seed under :data:`SEED_RUNS_KEY` (seed -> main posterior
path relative to the run), which is how an evaluation finds every posterior set of the run
(:func:`seed_posteriors`); each seed's own ``summary.json`` lists its per-target files.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from flatgp_torch.atomic import atomic_write_text
from flatgp_torch.config import ExperimentConfig
from flatgp_torch.rundir import POSTERIOR_FILE, SUMMARY_FILE, RunDirectory

__all__ = [
    "SEED_RUNS_KEY",
    "SeedRun",
    "config_for_seed",
    "posterior_entry",
    "seed_directory",
    "seed_posteriors",
]

#: Key of the top-level training summary listing every seed's posterior.
SEED_RUNS_KEY = "training_seeds"


def config_for_seed(config: ExperimentConfig, seed: int) -> ExperimentConfig:
    """``config`` training the single seed ``seed`` (``training.seed = seed``, no ``seeds``)."""
    training = dataclasses.replace(config.training, seed=seed, seeds=None)
    return dataclasses.replace(config, training=training)


def seed_directory(position: int, seed: int) -> str:
    """Directory of the ``position``-th training seed relative to the run (``"."`` for the first)."""
    return "." if position == 0 else f"seed-{seed}"


class SeedRun:
    """The directory of one training seed inside a run, usable in a worker process.

    It offers what the training pipeline uses of a
    :class:`~flatgp_torch.rundir.RunDirectory` (``path``, ``manifest``, ``file``,
    ``write_json``, ``stage``, ``timings``) without its lock and heartbeat, so it pickles;
    the parent run records the seed's stage times under ``"<stage> (seed <s>)"``
    (:meth:`record_timings`).
    """

    def __init__(self, run_path: Path, directory: str, seed: int, config_hash: str | None) -> None:
        self.root, self.directory, self.seed = Path(run_path), directory, seed
        self.path = self.root if directory == "." else self.root / directory
        self.manifest: dict[str, Any] = {"config_hash": config_hash}
        self.timings: dict[str, float] = {}

    def file(self, name: str) -> Path:
        target = self.path / name
        target.parent.mkdir(parents=True, exist_ok=True)
        return target

    def write_json(self, name: str, data: Any) -> Path:
        text = json.dumps(data, indent=2, allow_nan=False) + "\n"
        return atomic_write_text(self.file(name), text)

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - start

    def record_timings(self, run: RunDirectory, timings: Mapping[str, float]) -> None:
        """Add this seed's stage ``timings`` to ``run`` (keys ``"<stage> (seed <s>)"``)."""
        for name, seconds in timings.items():
            key = f"{name} (seed {self.seed})"
            run.timings[key] = run.timings.get(key, 0.0) + seconds


def seed_posteriors(posterior_path: Path, summary: Mapping[str, Any]) -> dict[int | None, Path]:
    """Every posterior of the training run of ``posterior_path``, by training seed.

    A summary without :data:`SEED_RUNS_KEY` (a single-seed run) gives the one posterior under
    its recorded ``seed`` (``None`` if unrecorded, as in runs of earlier versions).

    Raises:
        ValueError: a listed posterior file that does not exist.
    """
    listed = summary.get(SEED_RUNS_KEY)
    if not isinstance(listed, Mapping):
        seed = summary.get("seed")
        return {int(seed) if isinstance(seed, int) else None: posterior_path}
    root = posterior_path.parent
    paths: dict[int | None, Path] = {int(seed): root / rel for seed, rel in listed.items()}
    missing = [str(path) for path in paths.values() if not path.is_file()]
    if missing:
        raise ValueError(f"{root / SUMMARY_FILE}: listed posterior {missing[0]!r} does not exist")
    return paths


def posterior_entry(position: int, seed: int) -> str:
    """The posterior path of a seed relative to the run, as listed under :data:`SEED_RUNS_KEY`."""
    directory = seed_directory(position, seed)
    return POSTERIOR_FILE if directory == "." else f"{directory}/{POSTERIOR_FILE}"
