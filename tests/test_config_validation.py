"""Everything a config can get wrong is a one-line ConfigError before a run starts (issue 11)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from flatgp_torch import config as cfg
from flatgp_torch.control.settings import FilterSettings
from flatgp_torch.gp.defaults import MAX_CHOLESKY_SIZE
from flatgp_torch.pipelines.components import build_components


def _load(tmp_path: Path, text: str, overrides: tuple[str, ...] = ()) -> cfg.ExperimentConfig:
    path = tmp_path / "c.yaml"
    path.write_text(text)
    return cfg.load_config(path, overrides)


def _error(tmp_path: Path, text: str, overrides: tuple[str, ...] = ()) -> str:
    with pytest.raises(cfg.ConfigError) as caught:
        _load(tmp_path, text, overrides)
    message = str(caught.value)
    assert "\n" not in message
    return message


def test_a_date_stays_a_string(tmp_path: Path) -> None:
    assert _load(tmp_path, "output: {name: 2021-12-15}").output.name == "2021-12-15"
    assert _load(tmp_path, "", ("output.name=2021-12-15",)).output.name == "2021-12-15"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("system: {name: !!set {a, b}}", "unsupported YAML tag 'tag:yaml.org,2002:set'"),
        ("output: {name: !!binary aGVsbG8=}", "unsupported YAML tag 'tag:yaml.org,2002:binary'"),
        ("output: {name: !!timestamp 2021-12-15}", "unsupported YAML tag"),
        ("evaluation: !!omap [{seeds: [0]}]", "unsupported YAML tag"),
        ("gp: {lr: 0.1}\ngp: {iterations: 3}", "(line 2, column 1): duplicate key 'gp'"),
        ("gp: {lr: 0.1, lr: 0.2}", "duplicate key 'lr'"),
        ("output: {name: !!python/object:os.system x}", "could not determine a constructor"),
    ],
)
def test_non_json_yaml_and_duplicate_keys_are_refused(
    tmp_path: Path, text: str, message: str
) -> None:
    assert message in _error(tmp_path, text)


def test_aliases_are_resolved(tmp_path: Path) -> None:
    loaded = _load(tmp_path, "gp: {alpha_kernel: &k {kind: matern, nu: 1.5}, beta_kernel: *k}")
    assert loaded.gp.alpha_kernel == loaded.gp.beta_kernel == cfg.KernelConfig("matern", 1.5)


def test_an_override_path_that_does_not_exist_yet_is_validated_as_data(tmp_path: Path) -> None:
    message = _error(tmp_path, "", ("evaluation.seeds.0.x=1",))
    assert message == "evaluation.seeds: expected a list, got {'0': {'x': 1}} (dict)"


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("evaluation.seeds.0.x=1", "evaluation.seeds.0: cannot set key 'x' inside the scalar"),
        ("output.name.x=1", "output.name: cannot set key 'x' inside the scalar value 'c' (str)"),
        ("gp.alpha_kernel.min_lengthscale.x=1", "inside the scalar value None (NoneType)"),
    ],
)
def test_overrides_through_scalars_and_null_are_refused(
    tmp_path: Path, override: str, message: str
) -> None:
    text = (
        "output: {name: c}\ngp: {alpha_kernel: {min_lengthscale: null}}\nevaluation: {seeds: [0]}"
    )
    assert message in _error(tmp_path, text, (override,))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("training: {duration: 6.255}", "training.duration: 6.255 s must be an integer multiple"),
        ("evaluation: {duration: 0.015}", "evaluation.duration: 0.015 s must be an integer"),
        ("evaluation: {duration: 0.005}", "evaluation.duration"),
        ("training: {seed: 9223372036854775808}", "training.seed: must be in [0, 2^63)"),
        ("evaluation: {seeds: [0, 9223372036854775808]}", "evaluation.seeds: must be a non-empty"),
        (
            "evaluation: {scenarios: [{omegas: [0.3, 315]}]}",
            "evaluation.scenarios.0.omegas.1: omega = 315.0 rad/s is not below the Nyquist rate",
        ),
        ("training: {reference: {omega: 400}}", "training.reference.omega: omega = 400.0"),
        ("output: {name: /tmp/elsewhere}", "output.name: '/tmp/elsewhere' must be a relative"),
        ("output: {name: ../up}", "output.name: '../up' must be a relative path"),
        ("output: {name: a/../../b}", "output.name"),
        ("output: {name: 'C:\\\\x'}", "output.name"),
    ],
)
def test_cross_field_rules(tmp_path: Path, text: str, message: str) -> None:
    assert message in _error(tmp_path, text)


def test_the_nyquist_rate_is_pi_over_control_dt(tmp_path: Path) -> None:
    below = math.pi / 0.01 * (1 - 1e-9)
    assert _load(tmp_path, f"evaluation: {{scenarios: [{{omegas: [{below!r}]}}]}}")
    assert "Nyquist" in _error(
        tmp_path, f"evaluation: {{scenarios: [{{omegas: [{math.pi / 0.01!r}]}}]}}"
    )


def test_the_seed_limit_is_what_numpy_and_torch_accept() -> None:
    largest = cfg.SEED_LIMIT - 1
    np.random.default_rng(largest).standard_normal()
    torch.Generator().manual_seed(largest)
    np.array([largest], dtype=np.int64)  # the results' seed column
    with pytest.raises(OverflowError):
        np.array([cfg.SEED_LIMIT], dtype=np.int64)


def test_the_default_controllers_run_on_every_evaluation_seed(tmp_path: Path) -> None:
    config = _load(tmp_path, "evaluation: {seeds: [5, 7]}")
    assert all(entry.seeds is None for entry in config.controllers)  # timed like the paper
    assert cfg.load_config(tmp_path / "c.yaml") == cfg.from_dict(cfg.to_dict(config))


def test_an_error_in_a_written_controller_names_what_the_user_wrote(tmp_path: Path) -> None:
    text = "evaluation: {seeds: [1]}\ncontrollers: [{name: socp, seeds: [0]}]"
    assert _error(tmp_path, text).startswith("controllers.0.seeds: [0] not among")


def test_defaults_come_from_their_single_owners() -> None:
    settings = FilterSettings()
    socp = [entry for entry in cfg.default_controllers() if entry.name == "socp"]
    assert {entry.params["method"] for entry in socp} == {"exact", "clarabel"}
    for entry in socp:
        assert (entry.params["beta_half"], entry.params["rho"]) == (
            settings.beta_half,
            settings.rho,
        )
    assert cfg.GpConfig().max_cholesky_size == MAX_CHOLESKY_SIZE


def test_keys_read_by_each_stage() -> None:
    sections = {field for field in cfg.ExperimentConfig.__dataclass_fields__}
    for stage in cfg.STAGES:
        assert set(cfg.keys_read_by(stage)) <= sections
    assert set(cfg.keys_read_by("train")) == sections
    assert sections - set(cfg.keys_read_by("evaluate")) == {"training", "gp"}
    overrides = ["training.seed=3", "gp.lr=0.5", "evaluation.seeds=[0]", "lqr.R=1"]
    assert cfg.ignored_overrides("evaluate", overrides) == ["training.seed=3", "gp.lr=0.5"]
    assert cfg.ignored_overrides("train", overrides) == []
    with pytest.raises(ValueError, match="unknown stage 'fit'"):
        cfg.keys_read_by("fit")


def test_null_controllers_are_the_default_list(tmp_path: Path) -> None:
    # found by the fuzz test: `--set controllers=` used to reach the non-empty check with None
    assert _load(tmp_path, "", ("controllers=",)).controllers == cfg.default_controllers()
    assert "controllers: must be a non-empty list" in _error(tmp_path, "controllers: []")


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ("{rh: 1.0}", "controllers.0.params.rh: unknown parameter 'rh' (did you mean 'rho'?)"),
        ("{rho: -1}", "controllers.0.params: rho must be finite and > 0, got -1"),
        ("{method: cvx}", "controllers.0.params: method must be one of ('exact', 'clarabel')"),
        ("{beta_half: x}", "controllers.0.params"),
    ],
)
def test_socp_parameters_are_filter_settings_checked_before_a_run(
    tmp_path: Path, params: str, message: str
) -> None:
    config = _load(tmp_path, f"controllers: [{{name: socp, params: {params}}}]")
    with pytest.raises(cfg.ConfigError) as caught:
        build_components(config)
    assert str(caught.value).startswith(message)


def test_the_default_flat_state_sensor_measures_the_whole_flat_state() -> None:
    components = build_components(cfg.ExperimentConfig())
    assert components.sensor().indices == tuple(range(components.flat_order))


def test_an_integer_beyond_the_conversion_limit_is_a_config_error(tmp_path: Path) -> None:
    huge = "1" + "0" * 5000
    assert "integer out of range" in _error(tmp_path, f"gp: {{lr: {huge}}}")
    message = _error(tmp_path, "", (f"gp.lr={huge}",))
    assert message.startswith("gp.lr: --set value '1000") and len(message) < 200
