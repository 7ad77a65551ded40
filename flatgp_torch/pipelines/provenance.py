"""What the training pipeline records about its experiment in the posterior file, and reads back.

The block sits under :data:`EXPERIMENT_METADATA_KEY` of the posterior's user metadata: the
system's name with its true and nominal parameters, the flat-state dimension and the hash of
the config that trained it. The evaluation refuses a posterior of another system or dimension.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from flatgp_torch.gp.posterior import AffinePosterior
from flatgp_torch.systems import FlatSystem

__all__ = ["EXPERIMENT_METADATA_KEY", "experiment_block", "experiment_metadata"]

#: Key of the posterior's user metadata written by the training pipeline.
EXPERIMENT_METADATA_KEY = "experiment"


def experiment_block(
    system_name: str, plant: FlatSystem, nominal: FlatSystem, config_hash: object
) -> dict[str, Any]:
    """The user metadata of a posterior trained on ``plant`` with nominal model ``nominal``."""
    return {
        EXPERIMENT_METADATA_KEY: {
            "system": {
                "name": system_name,
                "true_params": dataclasses.asdict(plant.params),
                "nominal_params": dataclasses.asdict(nominal.params),
            },
            "state_dim": plant.flat_order,
            "config_hash": config_hash,
        }
    }


def experiment_metadata(posterior: AffinePosterior) -> dict[str, Any]:
    """The training pipeline's block of the posterior's user metadata ({} if absent)."""
    user = posterior.metadata.get("user")
    block = user.get(EXPERIMENT_METADATA_KEY) if isinstance(user, dict) else None
    return block if isinstance(block, dict) else {}
