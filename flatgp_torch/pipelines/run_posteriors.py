r"""The posteriors of one training run: which file holds which model, and which panel reads which.

A training run fits one forward GP (and, when a config lists the robust LQR of [5], one inverse
GP) per entry of ``training.targets``:

==========  ======================================================================
``ekf``     the EKF/RTS estimates :math:`(\hat z, \hat v)` from the noisy sensors
``exact``   the simulator's true flat state and flat input (no sensor; the paper's setting)
==========  ======================================================================

The first entry is the run's *main* posterior, ``posterior.safetensors`` (the file that
``evaluate.py`` finds in the latest training run); the others are
``posterior_<targets>.safetensors``; the inverse GPs are ``inverse_posterior.safetensors`` and
``inverse_posterior_<targets>.safetensors``. The run's ``summary.json`` lists them under
``"posteriors"`` (:func:`posterior_manifest`).

The evaluation feeds each state-feedback panel the posterior of its own setting
(:data:`PANEL_TARGETS`: ``true`` reads the ``exact`` posterior, ``ekf`` the ``ekf`` one) when
the run has it, else the main one. These files exist once per training seed
(:mod:`~flatgp_torch.pipelines.seed_runs`: the first seed's at the top of the run, seed ``s``'s
in ``seed-<s>/``, each directory with its own ``summary.json``); the evaluation builds one
:class:`PosteriorSet` per seed. ``evaluate.py --posterior PATH`` chooses the training run (the
directory of ``PATH``, whose ``summary.json`` lists the siblings and the seeds) instead of the
latest one: a file at the top of a run evaluates every training seed of it, a file in
``seed-<s>/`` that seed alone, and a file without a ``summary.json`` beside it serves every panel
alone. To evaluate every panel with one posterior, train with one entry in ``training.targets``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flatgp_torch.config import ExperimentConfig
from flatgp_torch.control.controllers import CONTROLLERS
from flatgp_torch.control.robust_inverse import InverseRobustLQR
from flatgp_torch.gp.inverse_posterior import InversePosterior
from flatgp_torch.gp.inverse_posterior_file import read_inverse_posterior_file
from flatgp_torch.gp.multi_output_posterior import MultiOutputPosterior
from flatgp_torch.gp.multi_output_posterior import load_posterior as load_any_posterior
from flatgp_torch.gp.posterior import AffinePosterior
from flatgp_torch.pipelines.components import Components
from flatgp_torch.pipelines.provenance import (
    EXPERIMENT_METADATA_KEY,
    experiment_block,
    experiment_metadata,
)
from flatgp_torch.rundir import POSTERIOR_FILE

__all__ = [
    "INVERSE_FILE",
    "PANEL_TARGETS",
    "PanelModels",
    "PosteriorSet",
    "forward_file_name",
    "inverse_file_name",
    "load_inverse_posterior",
    "load_run_posterior",
    "posterior_manifest",
    "posterior_metadata",
    "reads_inverse_gp",
    "uses_inverse_gp",
]

#: The inverse GP of the main targets.
INVERSE_FILE = "inverse_posterior.safetensors"
#: The training targets each state-feedback panel prefers.
PANEL_TARGETS = {"true": "exact", "ekf": "ekf"}


def forward_file_name(targets: str, main: str) -> str:
    """``posterior.safetensors`` for the main targets, else ``posterior_<targets>.safetensors``."""
    return POSTERIOR_FILE if targets == main else f"posterior_{targets}.safetensors"


def inverse_file_name(targets: str, main: str) -> str:
    """``inverse_posterior.safetensors`` for the main targets, else ``..._<targets>...``."""
    return INVERSE_FILE if targets == main else f"inverse_posterior_{targets}.safetensors"


def posterior_manifest(targets: tuple[str, ...], with_inverse: bool) -> dict[str, dict[str, Any]]:
    """``summary.json["posteriors"]``: per targets, the forward and inverse file names."""
    main = targets[0]
    return {
        t: {
            "forward": forward_file_name(t, main),
            "inverse": inverse_file_name(t, main) if with_inverse else None,
        }
        for t in targets
    }


def reads_inverse_gp(controller: str) -> bool:
    """Whether the controller registered as ``controller`` reads the inverse GP of [5]."""
    return controller in CONTROLLERS and issubclass(CONTROLLERS[controller], InverseRobustLQR)


def uses_inverse_gp(config: ExperimentConfig) -> bool:
    """Whether a controller of ``config`` reads the inverse GP (the robust LQR of [5])."""
    return any(reads_inverse_gp(entry.name) for entry in config.controllers)


def posterior_metadata(components: Components, config_hash: object, targets: str) -> dict[str, Any]:
    """The experiment block of a posterior file, with its training targets and seed."""
    config = components.config
    block = experiment_block(config.system.name, components.plant, components.nominal, config_hash)
    block[EXPERIMENT_METADATA_KEY]["training"] = {
        "targets": targets,
        "seed": config.training.seed,
    }
    return block


def load_inverse_posterior(path: str | os.PathLike[str]) -> tuple[InversePosterior, Any]:
    """The numpy inverse GP of a file and its header (raises ``PosteriorFileError``)."""
    arrays, header = read_inverse_posterior_file(path)
    return InversePosterior(**arrays), header


def load_run_posterior(path: str | os.PathLike[str]) -> AffinePosterior | MultiOutputPosterior:
    r"""The numpy posterior of a training run's file: one flat output as an
    :class:`~flatgp_torch.gp.posterior.AffinePosterior`, several as a
    :class:`~flatgp_torch.gp.multi_output_posterior.MultiOutputPosterior` (output :math:`i` with
    the prior mean :math:`\hat\alpha_i + \hat\beta_i u` its section names), by the public
    :func:`flatgp_torch.load_posterior`."""
    return load_any_posterior(path)


@dataclass(frozen=True)
class PanelModels:
    """The models one state-feedback panel reads, and where they came from."""

    targets: str
    path: Path
    posterior: AffinePosterior
    inverse_path: Path | None = None
    inverse: InversePosterior | None = None

    def model_for(self, controller: str) -> Any:
        """What controller ``controller`` reads: the inverse GP for the robust LQR of [5], else
        the forward posterior."""
        if not reads_inverse_gp(controller):
            return self.posterior
        if self.inverse is None:
            raise ValueError(
                f"controller {controller!r} needs the inverse GP, but the training run of"
                f" {str(self.path)!r} has none; train again with this config"
            )
        return self.inverse

    def describe(self) -> dict[str, Any]:
        """The report's record of the panel's models: files, targets, training seed."""
        return {
            "posterior": str(self.path),
            "targets": self.targets,
            "training_seed": experiment_metadata(self.posterior).get("training", {}).get("seed"),
            "inverse_posterior": None if self.inverse_path is None else str(self.inverse_path),
        }


def _targets_of(posterior: AffinePosterior) -> str | None:
    training = experiment_metadata(posterior).get("training", {})
    targets = training.get("targets") if isinstance(training, Mapping) else None
    return targets if isinstance(targets, str) else None


@dataclass(frozen=True)
class PosteriorSet:
    """Every model of a training run the evaluation reads, by training targets."""

    by_targets: Mapping[str, PanelModels]
    main: str

    @classmethod
    def of_run(
        cls, path: Path, posterior: AffinePosterior, summary: Mapping[str, Any]
    ) -> PosteriorSet:
        """The set around the loaded main ``posterior`` at ``path``, with the sibling files
        that ``summary["posteriors"]`` lists."""
        manifest = summary.get("posteriors")
        manifest = manifest if isinstance(manifest, Mapping) else {}
        main = _targets_of(posterior) or next(iter(manifest), "ekf")
        directory = path.parent
        models: dict[str, PanelModels] = {}
        for targets, files in manifest.items():
            forward = path if targets == main else directory / str(files["forward"])
            inverse_name = files.get("inverse")
            inverse_path = None if inverse_name is None else directory / str(inverse_name)
            models[targets] = PanelModels(
                targets,
                forward,
                posterior if forward == path else _load_forward(forward),
                inverse_path,
                None if inverse_path is None else _load_inverse(inverse_path),
            )
        models.setdefault(main, PanelModels(main, path, posterior))
        return cls(models, main)

    def for_panel(self, state_feedback: str) -> PanelModels:
        """The models of a panel: its preferred targets if the run has them, else the main."""
        preferred = PANEL_TARGETS.get(state_feedback, self.main)
        return self.by_targets.get(preferred, self.by_targets[self.main])


def _load_forward(path: Path) -> AffinePosterior:
    try:
        return load_run_posterior(path)
    except (ValueError, OSError) as error:
        raise ValueError(f"cannot load posterior {str(path)!r}: {error}") from None


def _load_inverse(path: Path) -> InversePosterior:
    try:
        return load_inverse_posterior(path)[0]
    except (ValueError, OSError) as error:
        raise ValueError(f"cannot load inverse posterior {str(path)!r}: {error}") from None
