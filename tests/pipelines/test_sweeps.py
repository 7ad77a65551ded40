"""Sweeps: parsing, the cartesian product and its application to the config."""

from __future__ import annotations

from pathlib import Path

import pytest

from flatgp_torch.config import ConfigError, load_config
from flatgp_torch.pipelines.sweeps import apply_point, parse_sweep, sweep_points

PAPER = Path(__file__).resolve().parents[2] / "configs" / "quadrotor_1d.yaml"


def test_sweeps_form_the_cartesian_product_first_slowest() -> None:
    rho = parse_sweep("controllers.4.params.rho=[625, 1e4, 1e6]")
    beta = parse_sweep("controllers.4.params.beta_half=[1, 2]")
    assert rho == ("controllers.4.params.rho", (625, 1e4, 1e6))
    points = sweep_points([rho, beta])
    assert [tuple(p.values()) for p in points] == [
        (625, 1), (625, 2), (1e4, 1), (1e4, 2), (1e6, 1), (1e6, 2)
    ]  # fmt: skip
    assert sweep_points([]) == [{}]


def test_a_point_sets_its_keys_and_nothing_else() -> None:
    config = load_config(PAPER)
    swept = apply_point(config, {"controllers.4.params.rho": 1e6, "evaluation.seeds": [0, 7]})
    assert swept.controllers[4].params["rho"] == 1e6 and swept.evaluation.seeds == (0, 7)
    assert swept.controllers[3] == config.controllers[3] and swept.lqr == config.lqr
    assert apply_point(config, {}) is config


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("gp.lr=[0.1, 1]", "gp.lr: --sweep: evaluation does not read"),
        ("controllers.4.params.rho=625", "expects a non-empty list"),
        ("controllers.4.params.rho=[]", "expects a non-empty list"),
        ("controllers.4.params.rho=[1, 1]", "values repeat"),
        ("evaluation.sweeps=[{}]", "evaluation does not read"),
    ],
)
def test_bad_sweeps_are_one_line_naming_the_key(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_sweep(text)


def test_a_key_swept_twice_or_a_missing_path_is_refused() -> None:
    with pytest.raises(ConfigError, match="twice"):
        sweep_points([("lqr.R", (1,)), ("lqr.R", (2,))])
    with pytest.raises(ConfigError, match=r"controllers\.9: no list entry"):
        apply_point(load_config(PAPER), {"controllers.9.params.rho": 1.0})
