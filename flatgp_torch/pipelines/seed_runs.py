r"""Training seeds: one posterior per ``training.seeds`` entry inside one training run.

The first seed's files (``posterior.safetensors``, ``summary.json``, ``dataset.npz``,
``figures/``) lie at the top of the run directory, as for a single seed; every further seed
``s`` writes the same files into the subdirectory ``seed-<s>/``. The top-level summary lists
them all under :data:`SEED_RUNS_KEY` (seed -> posterior path relative to the run), which is how
an evaluation finds every posterior of the run (:func:`seed_posteriors`).
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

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
    """A :class:`~flatgp_torch.rundir.RunDirectory` seen from one seed's subdirectory.

    Files go to ``<run>/<directory>/``; stage times are recorded in the parent run under
    ``"<stage> (seed <s>)"`` and read back per seed by :attr:`timings`.
    """

    def __init__(self, run: RunDirectory, directory: str, seed: int) -> None:
        self.run, self.directory, self.seed = run, directory, seed
        self.path = (run.path / directory).resolve() if directory != "." else run.path
        self.manifest = run.manifest

    def _stage_name(self, name: str) -> str:
        return f"{name} (seed {self.seed})"

    def file(self, name: str) -> Path:
        return self.run.file(name if self.directory == "." else f"{self.directory}/{name}")

    def write_json(self, name: str, data: Any) -> Path:
        return self.run.write_json(
            name if self.directory == "." else f"{self.directory}/{name}", data
        )

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[None]:
        with self.run.stage(self._stage_name(name)):
            yield

    @property
    def timings(self) -> dict[str, float]:
        suffix = f" (seed {self.seed})"
        return {
            key[: -len(suffix)]: value
            for key, value in self.run.timings.items()
            if key.endswith(suffix)
        }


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
