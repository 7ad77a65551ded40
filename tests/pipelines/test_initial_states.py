"""Random initial states per noise seed (evaluation.initial_state_std)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from flatgp_torch.config import apply_overrides, from_dict, load_config, to_dict
from flatgp_torch.pipelines.components import build_components, reference_from_config
from flatgp_torch.pipelines.rollout_tasks import INITIAL_STATE_STREAM, initial_states

QUICK = Path(__file__).resolve().parents[2] / "configs" / "quick.yaml"
SPEC = {"kind": "t_sin", "amplitude": 0.2, "omega": 0.5}


def _components(*overrides: str):
    return build_components(from_dict(apply_overrides(to_dict(load_config(QUICK)), overrides)))


def test_off_by_default_and_drawn_from_the_seed_when_on() -> None:
    reference = reference_from_config(SPEC, "spec")
    assert initial_states(_components(), [reference], [0]) is None
    components = _components("evaluation.initial_state_std=[0.1, 0.2, 0.0]")
    states = initial_states(components, [reference] * 3, [0, 1, 0])
    assert np.array_equal(states[0], states[2]) and not np.array_equal(states[0], states[1])
    z_ref, _ = reference.flat(0.0, 3)
    xi = np.random.default_rng((1, INITIAL_STATE_STREAM)).normal(size=3)
    expected = np.asarray(z_ref) + np.array([0.1, 0.2, 0.0]) * xi
    # The plant's flat output map brings the state back to the drawn flat state.
    assert np.allclose(components.plant.state_to_flat(states[1]), expected, atol=1e-12)
