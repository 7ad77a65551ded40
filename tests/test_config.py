"""Tests of the experiment config: paper defaults, strict validation, overrides, round trips."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import yaml

from flatgp_torch import config as cfg
from flatgp_torch.pipelines.components import build_components
from flatgp_torch.strict_yaml import load_strict
from flatgp_torch.systems import make_system

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
CONFIGS = sorted(CONFIG_DIR.glob("*.yaml"))


def _error(raw: dict) -> str:
    with pytest.raises(cfg.ConfigError) as info:
        cfg.from_dict(raw)
    message = str(info.value)
    assert "\n" not in message
    return message


def test_defaults_are_the_papers_experiment() -> None:
    config = cfg.from_dict({})
    assert config.system.name == "quadrotor_1d"
    assert config.lqr.Q == (20.0, 15.0, 5.0) and config.lqr.R == 0.1
    reference = config.training.reference
    assert (reference.kind, reference.amplitude, reference.omega) == ("t_sin", 1.0, 1.0)
    # the GP trains on the paper's 5 s; the block after them is held out
    assert config.training.duration * (1 - config.training.held_out_fraction) == 5.0
    (scenario,) = config.evaluation.scenarios
    assert scenario.amplitude == 0.2 and scenario.omegas == (0.3, 0.5, 0.7, 0.9)
    assert config.evaluation.input_bounds == (None, (-math.radians(15.0), math.radians(15.0)))
    socp = {c.label: c for c in config.controllers}["socp"]
    assert socp.params == {"beta_half": 2.0, "rho": 625.0, "method": "exact"}
    names = {c.name for c in config.controllers}
    assert names == {
        "nominal_lqr",
        "closed_form",
        "constrained_qp",
        "robust_lqr",
        "robust_lqr_exact",
        "socp",
    }


def test_defaults_equal_the_paper_config() -> None:
    """configs/quadrotor_1d.yaml spells the paper's experiment out; the schema defaults are it.

    Three entries say the same thing differently, so each is checked for its meaning:
    ``output.name`` is the file's stem, ``{}`` parameters are the system's own defaults (the
    plant's, not ours, is the truth), and ``sensor.indices: null`` is the whole flat state.
    One is a modelling choice of the paper config (the bound on the alpha lengthscales, see
    docs/experiments.md). Four set the size of the run, not the experiment: the paper config repeats it over five
    training seeds on every core, with the cvxpy timing entries on the first training seed and noise seed only,
    and times the other entries on those seeds too; the defaults train ``training.seed`` alone on one
    process and time every rollout.
    """
    paper = cfg.to_dict(cfg.load_config(CONFIG_DIR / "quadrotor_1d.yaml"))
    defaults = cfg.to_dict(cfg.ExperimentConfig())
    assert (paper["output"].pop("name"), defaults["output"].pop("name")) == (
        "quadrotor_1d",
        "experiment",
    )
    for variant in ("true", "nominal"):
        system_defaults = dataclasses.asdict(make_system("quadrotor_1d", variant=variant).params)
        assert paper["system"].pop(f"{variant}_params") == system_defaults
        assert defaults["system"].pop(f"{variant}_params") == {}
    assert paper["sensor"].pop("indices") == [0, 1, 2]
    assert defaults["sensor"].pop("indices") is None
    assert build_components(cfg.ExperimentConfig()).sensor().indices == (0, 1, 2)
    assert paper["training"].pop("seeds") == [0, 1, 2, 3, 4]
    # the paper config bounds the alpha lengthscales (docs/experiments.md, issue 9 seed 0)
    assert paper["gp"]["alpha_kernel"].pop("min_lengthscale") == 0.5
    assert defaults["gp"]["alpha_kernel"].pop("min_lengthscale") is None
    timed = [entry for entry in paper["controllers"] if entry["max_training_seeds"] is not None]
    assert [entry["label"] for entry in timed] == ["constrained_qp_clarabel", "socp_clarabel"]
    for entry in timed:  # the timing entries run on the first training seed and noise seed
        assert (entry.pop("max_training_seeds"), entry.pop("seeds")) == (1, [0])
        entry["max_training_seeds"], entry["seeds"] = None, None
    assert defaults["training"].pop("seeds") is None
    # the fast-path entries are timed where the timing entries run (issue 9, session 7)
    assert paper["evaluation"].pop("timed_rollouts") == "first_seeds"
    assert defaults["evaluation"].pop("timed_rollouts") == "all"
    assert paper["execution"].pop("workers") == "auto"
    assert defaults["execution"].pop("workers") == 1
    assert paper == defaults


@pytest.mark.parametrize("path", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_shipped_configs_load_and_round_trip(path: Path) -> None:
    config = cfg.load_config(path)
    assert config.output.name == path.stem
    again = cfg.from_dict(yaml.safe_load(cfg.dump_yaml(config)))
    assert again == config
    assert cfg.config_hash(again) == cfg.config_hash(config)


def test_paper_config_states_the_paper_values() -> None:
    config = cfg.load_config(CONFIG_DIR / "quadrotor_1d.yaml")
    assert dict(config.system.true_params) == {"tau": 0.2, "thrust": 10.0, "drag": 0.3}
    assert dict(config.system.nominal_params) == {"tau": 0.15, "thrust": 7.0, "drag": 0.0}
    # the paper's -15 <= u <= 15 on the commanded pitch, read as degrees (u is in rad)
    bound = config.evaluation.input_bounds[1]
    assert config.evaluation.input_bounds[0] is None
    assert bound == pytest.approx((-math.radians(15.0), math.radians(15.0)), rel=1e-15)
    assert len(config.evaluation.seeds) >= 3


@pytest.mark.parametrize(
    ("raw", "expected"),
    [
        (
            {"gp": {"iteratons": 3}},
            "gp.iteratons: unknown key 'iteratons' (did you mean 'iterations'?)",
        ),
        ({"trainig": {}}, "trainig: unknown key 'trainig' (did you mean 'training'?)"),
        ({"gp": {"iterations": "many"}}, "gp.iterations: expected an integer, got 'many' (str)"),
        ({"gp": {"iterations": 2.5}}, "gp.iterations: expected an integer, got 2.5 (float)"),
        ({"gp": {"nominal_mean": 1}}, "gp.nominal_mean: expected true or false, got 1 (int)"),
        ({"gp": {"lr": True}}, "gp.lr: expected a finite number, got True (bool)"),
        ({"gp": {"lr": -0.1}}, "gp.lr: must be > 0, got -0.1"),
        ({"gp": {"iterations": 0}}, "gp.iterations: must be in [1, 100000], got 0"),
        ({"gp": {"iterations": 10**23}}, f"gp.iterations: must be in [1, 100000], got {10**23}"),
        (
            {"gp": {"alpha_kernel": {"nu": 2}}},
            "gp.alpha_kernel.nu: expected one of [0.5, 1.5, 2.5], got 2",
        ),
        (
            {"gp": {"beta_kernel": {"min_lengthscale": 0}}},
            "gp.beta_kernel.min_lengthscale: must be > 0, got 0",
        ),
        (
            {"gp": {"alpha_kernel": {"min_lengthscale": "wide"}}},
            "gp.alpha_kernel.min_lengthscale: expected a finite number, got 'wide' (str)",
        ),
        (
            {"gp": {"beta_kernel": {"max_outputscale": 0}}},
            "gp.beta_kernel.max_outputscale: must be > 0, got 0",
        ),
        (
            {"gp": {"beta_kernel": {"max_outputscale": 1e-7}}},
            "gp.beta_kernel.max_outputscale: must be above the outputscale's lower bound 1e-06,"
            " got 1e-07",
        ),
        (
            {"gp": {"alpha_kernel": {"max_outputscale": "tight"}}},
            "gp.alpha_kernel.max_outputscale: expected a finite number, got 'tight' (str)",
        ),
        (
            {"gp": {"beta_kernel": {"outputscale_prior": {"kind": "half_normal"}}}},
            "gp.beta_kernel.outputscale_prior: missing required key(s) ['scale']",
        ),
        (
            {"gp": {"beta_kernel": {"outputscale_prior": {"scale": 0}}}},
            "gp.beta_kernel.outputscale_prior.scale: must be > 0, got 0",
        ),
        (
            {"gp": {"alpha_kernel": {"outputscale_prior": {"scale": 1, "kind": "log_normal"}}}},
            "gp.alpha_kernel.outputscale_prior.kind: expected one of ['half_normal', 'half_cauchy'],"
            " got 'log_normal'",
        ),
        (
            {"gp": {"beta_kernel": {"outputscale_prior": 20}}},
            "gp.beta_kernel.outputscale_prior: expected a mapping, got 20 (int)",
        ),
        ({"gp": [1]}, "gp: expected a mapping, got [1] (list)"),
        (
            {"lqr": {"Q": [1, -1, 1]}},
            "lqr.Q: must be a non-empty list of values > 0, got [1, -1, 1]",
        ),
        ({"lqr": {"Q": [1, "x"]}}, "lqr.Q.1: expected a finite number, got 'x' (str)"),
        ({"sensor": {"dropout": 1.0}}, "sensor.dropout: must be in [0, 1), got 1.0"),
        (
            {"training": {"sim_dt": 0.003}},
            "training.sim_dt: control_dt = 0.01 must be an integer multiple of sim_dt = 0.003",
        ),
        (
            {"training": {"num_points": 500}},
            "training.num_points: must be <= the 499 samples before the held-out block (the last 125 of 624), got 500",
        ),
        (
            {"evaluation": {"input_bounds": [None, [3, -3]]}},
            "evaluation.input_bounds.1: needs u_min < u_max, got [3.0, -3.0]",
        ),
        (
            {"evaluation": {"input_bounds": [[1, 2, 3]]}},
            "evaluation.input_bounds.0: expected a list of 2 values, got [1, 2, 3]",
        ),
        (
            {"evaluation": {"state_feedback": ["ekf", "tru"]}},
            "evaluation.state_feedback.1: expected one of ['ekf', 'true'], got 'tru'",
        ),
        (
            {"evaluation": {"seeds": [0, 0]}},
            "evaluation.seeds: must be a non-empty list of distinct integers in [0, 2^63), got [0, 0]",
        ),
        (
            {"evaluation": {"omegas": [1]}},
            "evaluation.omegas: unknown key 'omegas' (valid: control_dt, duration, initial_state_std, input_bounds, scenarios, seeds, sim_dt, state_feedback, sweeps, timed_rollouts)",
        ),
        ({"controllers": [{"label": "x"}]}, "controllers.0: missing required key(s) ['name']"),
        (
            {"controllers": [{"name": "socp"}, {"name": "socp"}]},
            "controllers: duplicate controller labels ['socp']",
        ),
        (
            {"controllers": [{"name": "socp", "params": {"rho": [1]}}]},
            "controllers.0.params.rho: expected a number, string or boolean, got [1] (list)",
        ),
        (
            {"controllers": [{"name": "socp", "seeds": [7]}]},
            "controllers.0.seeds: [7] not among evaluation.seeds [0, 1, 2]",
        ),
        (
            {"controllers": [{"name": "socp", "max_training_seeds": 0}]},
            "controllers.0.max_training_seeds: must be >= 1, got 0",
        ),
        ({"controllers": []}, "controllers: must be a non-empty list, got []"),
    ],
)
def test_invalid_values_name_the_dotted_key(raw: dict, expected: str) -> None:
    assert _error(raw) == expected


def test_yaml12_exponent_floats_are_numbers() -> None:
    # PyYAML (YAML 1.1) reads 1e-3 as a string; the schema accepts it as the float it means.
    assert yaml.safe_load("lr: 1e-3")["lr"] == "1e-3"
    assert cfg.from_dict(load_strict("gp: {lr: 1e-3}")).gp.lr == 1e-3


def test_overrides_are_yaml_scalars_never_code() -> None:
    assert cfg.parse_override("gp.iterations=50") == (["gp", "iterations"], 50)
    assert cfg.parse_override("evaluation.seeds=[0, 1]") == (["evaluation", "seeds"], [0, 1])
    assert cfg.parse_override("gp.nominal_mean=false") == (["gp", "nominal_mean"], False)
    assert cfg.parse_override("output.name=") == (["output", "name"], None)
    _, value = cfg.parse_override("gp.lr=__import__('os').getcwd()")
    assert value == "__import__('os').getcwd()"  # a string, never evaluated
    with pytest.raises(cfg.ConfigError, match=r"gp\.lr: expected a finite number"):
        cfg.from_dict(cfg.apply_overrides({}, ["gp.lr=__import__('os').getcwd()"]))


def test_overrides_set_nested_and_list_entries() -> None:
    raw = {"gp": {"lr": 0.1}, "controllers": [{"name": "socp"}]}
    data = cfg.apply_overrides(raw, ["gp.lr=0.2", "controllers.0.params.rho=100", "lqr.R=1"])
    assert data == {
        "gp": {"lr": 0.2},
        "controllers": [{"name": "socp", "params": {"rho": 100}}],
        "lqr": {"R": 1},
    }
    assert raw == {"gp": {"lr": 0.1}, "controllers": [{"name": "socp"}]}  # not mutated
    config = cfg.from_dict(data)
    assert config.controllers[0].params["rho"] == 100 and config.lqr.R == 1.0


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("gp.iterations", "--set: expected dotted.key=value, got 'gp.iterations'"),
        ("gp..lr=1", "--set: expected dotted.key=value, got 'gp..lr=1'"),
        ("0\n0=\x1b", "--set: expected dotted.key=value, got '0\\n0=\\x1b'"),  # stress run
        ("controllers.7.name=socp", "controllers.7: no list entry '7' (length 1)"),
        ("gp.lr.value=1", "gp.lr: cannot set key 'value' inside the scalar value 0.1 (float)"),
        ("gp.lr=[1", "gp.lr: --set value '[1' (line 1, column 3): "),
    ],
)
def test_malformed_overrides(override: str, expected: str) -> None:
    with pytest.raises(cfg.ConfigError) as info:
        cfg.apply_overrides({"gp": {"lr": 0.1}, "controllers": [{"name": "socp"}]}, [override])
    assert str(info.value).startswith(expected)


def test_load_config_defaults_name_and_overrides_controllers(tmp_path: Path) -> None:
    path = tmp_path / "mine.yaml"
    path.write_text("gp: {iterations: 7}\n")
    config = cfg.load_config(path, ["controllers.4.params.rho=10"])
    assert config.output.name == "mine" and config.gp.iterations == 7
    assert [c.label for c in config.controllers] == [c.label for c in cfg.from_dict({}).controllers]
    assert config.controllers[4].params["rho"] == 10.0
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert cfg.load_config(empty).gp == cfg.GpConfig()


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("gp: {iterations: [1,\n", "invalid YAML in '{path}' (line 2, column 1): "),
        ("- 1\n- 2\n", "config '{path}' must be a YAML mapping, got [1, 2] (list)"),
    ],
)
def test_load_config_rejects_bad_files(tmp_path: Path, text: str, expected: str) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(cfg.ConfigError) as info:
        cfg.load_config(path)
    assert str(info.value).startswith(expected.format(path=path))
    assert "\n" not in str(info.value)


def test_load_config_rejects_missing_file(tmp_path: Path) -> None:
    with pytest.raises(cfg.ConfigError, match=r"cannot read config '.*nope\.yaml': No such file"):
        cfg.load_config(tmp_path / "nope.yaml")


def test_config_hash_tracks_the_experiment_not_the_output() -> None:
    base = cfg.from_dict({})
    assert cfg.config_hash(base) == cfg.config_hash(cfg.from_dict({"output": {"runs_root": "x"}}))
    assert cfg.config_hash(base) != cfg.config_hash(cfg.from_dict({"gp": {"iterations": 3}}))
    assert len(cfg.config_hash(base)) == 16


def test_config_is_frozen() -> None:
    config = cfg.from_dict({"system": {"true_params": {"tau": 0.2}}})
    with pytest.raises(AttributeError):
        config.gp = cfg.GpConfig()  # type: ignore[misc]
    with pytest.raises(TypeError):
        config.system.true_params["tau"] = 1.0  # type: ignore[index]


def test_max_outputscale_defaults_to_unbounded_and_is_overridable() -> None:
    assert cfg.from_dict({}).gp.beta_kernel.max_outputscale is None
    config = cfg.from_dict(cfg.apply_overrides({}, ["gp.beta_kernel.max_outputscale=100"]))
    assert config.gp.beta_kernel.max_outputscale == 100.0
    assert config.gp.alpha_kernel.max_outputscale is None


def test_outputscale_prior_defaults_to_none_and_is_overridable() -> None:
    assert cfg.from_dict({}).gp.beta_kernel.outputscale_prior is None
    override = "gp.beta_kernel.outputscale_prior={kind: half_cauchy, scale: 20}"
    config = cfg.from_dict(cfg.apply_overrides({}, [override]))
    assert config.gp.beta_kernel.outputscale_prior == cfg.OutputscalePriorConfig(
        20.0, "half_cauchy"
    )
    assert cfg.from_dict(
        {"gp": {"beta_kernel": {"outputscale_prior": {"scale": 5}}}}
    ).gp.beta_kernel.outputscale_prior == cfg.OutputscalePriorConfig(5.0, "half_normal")
    assert config.gp.alpha_kernel.outputscale_prior is None


def test_min_lengthscale_defaults_to_the_library_bound_and_is_overridable() -> None:
    assert cfg.from_dict({}).gp.beta_kernel.min_lengthscale is None
    config = cfg.from_dict(cfg.apply_overrides({}, ["gp.beta_kernel.min_lengthscale=1e-1"]))
    assert config.gp.beta_kernel.min_lengthscale == 0.1
    assert config.gp.alpha_kernel.min_lengthscale is None
