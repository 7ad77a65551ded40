"""The planar quadrotor's config: what it resolves to, and every bad multi-input setting refused
by both CLIs with one line naming the key, exit code 2 and nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest

from flatgp_torch.cli import evaluate_main, train_main
from flatgp_torch.config import ConfigError, load_config
from flatgp_torch.config_plant import reference_arguments
from flatgp_torch.control.chance_constraints import ChanceConstraint
from flatgp_torch.pipelines.components import build_components, reference_from_config
from flatgp_torch.references import Circle, FigureEight, PerAxisTimeSine
from flatgp_torch.systems import make_system
from tests.helpers.cli_runs import assert_one_line_error

PLANAR = Path(__file__).resolve().parents[1] / "configs" / "planar_quadrotor.yaml"


def test_planar_config_resolves_to_the_plant_and_its_references() -> None:
    config = load_config(PLANAR)
    components = build_components(config)
    plant = make_system("planar_quadrotor", variant="true")
    assert components.flat_orders == plant.flat_orders == (3, 3)
    assert len(config.lqr.Q) == plant.flat_order
    # the nominal model is wrong in the thrust gain, the pitch time constant and the drag
    true, nominal = components.plant.params, components.nominal.params
    assert nominal.thrust_gain != true.thrust_gain and nominal.tau != true.tau
    assert nominal.drag == 0.0 < true.drag
    kinds = {type(reference_from_config(r, "x")) for s in config.evaluation.scenarios
             for r in s.references()}  # fmt: skip
    assert kinds == {Circle, FigureEight, PerAxisTimeSine}
    training = reference_from_config(config.training.reference, "training.reference")
    assert isinstance(training, PerAxisTimeSine) and training.num_outputs == 2
    assert config.evaluation.input_bounds[1][0] is None  # thrust rate free, pitch bounded
    low, high = config.evaluation.input_bounds[1][1]
    assert low < 0 < high
    (constraint,) = components.state_constraints()
    assert ChanceConstraint.from_mapping(constraint).epsilon == 0.05
    names = {entry.name for entry in config.controllers}
    assert names == {"nominal_lqr", "closed_form", "constrained_qp", "socp"}


def test_plane_reference_arguments_follow_the_constructors() -> None:
    spec = {"kind": "per_axis_t_sin", "amplitude": 1.0, "omega": 2.0}
    arguments = reference_arguments({**spec, "amplitudes": [0.3, 0.2], "omega_ratios": [1, 1.5]})
    assert arguments == {"kind": "per_axis_t_sin", "amplitudes": [0.3, 0.2], "omegas": [2.0, 3.0]}
    circle = reference_arguments({"kind": "circle", "amplitude": 0.5, "omega": 1.0})
    assert circle == {"kind": "circle", "radius": 0.5, "omega": 1.0}
    eight = reference_arguments({"kind": "figure_eight", "amplitude": 0.4, "omega": 1.0})
    assert (eight["amplitude_x"], eight["amplitude_z"]) == (0.4, 0.4)
    # a single-output kind keeps today's arguments exactly
    siso = {"kind": "t_sin", "amplitude": 0.2, "omega": 0.5}
    assert reference_arguments(siso) == siso


def test_the_figure_eights_z_axis_is_what_the_nyquist_check_reads() -> None:
    # omega = 200 rad/s is below pi / 0.01 = 314 rad/s, 2 omega on the z axis is not
    with pytest.raises(ConfigError, match=r"evaluation\.scenarios\.0\.omegas\.0"):
        load_config(
            PLANAR,
            ["evaluation.scenarios=[{kind: figure_eight, amplitude: 0.1, omegas: [200.0]}]"],
        )


BAD_PLANAR = [
    (["controllers=[{name: robust_lqr}]"], "controllers.0.name", "bounds one scalar"),
    (["controllers=[{name: robust_lqr_exact}]"], "controllers.0.name", "m = 2 inputs"),
    (["evaluation.input_bounds=[[-1.0, 1.0]]"], "evaluation.input_bounds.0", "needs 2 entries"),
    (["evaluation.input_bounds=[[null, [1.0, -1.0]]]"], "evaluation.input_bounds.0.1", "u_min <"),
    (["evaluation.input_bounds=[[null, null]]"], "evaluation.input_bounds.0", "write null"),
    (
        ["evaluation.input_bounds=[[-1.0, 1.0], [null, [-1.0, 1.0]]]"],
        "evaluation.input_bounds",
        "mixes",
    ),
    (["state_constraints=[{a: [1.0, 0.0], b: 1.0, epsilon: 0.05}]"], "state_constraints.0.a", "6"),
    (
        ["state_constraints=[{a: [1, 0, 0, 0, 0, 0], b: 1.0, epsilon: 0.7}]"],
        "state_constraints.0.epsilon",
        "in (0, 0.5]",
    ),
    (
        ["state_constraints=[{a: [0, 0, 0, 0, 0, 0], b: 1.0, epsilon: 0.1}]"],
        "state_constraints.0.a",
        "all zeros",
    ),
    (["state_constraints=[{a: [1, 0, 0, 0, 0, 0], b: 1.0}]"], "state_constraints.0", "epsilon"),
    (["training.reference={kind: t_sin}"], "training.reference.kind", "1 axes"),
    (["training.reference={kind: per_axis_t_sin}"], "training.reference.amplitudes", "one"),
    (
        ["training.reference={kind: circle, amplitudes: [1.0, 1.0]}"],
        "training.reference.amplitudes",
        "not read",
    ),
    (
        ["evaluation.scenarios=[{kind: figure_eight, amplitudes: [1.0], omegas: [0.5]}]"],
        "evaluation.scenarios.0.amplitudes",
        "needs 2",
    ),
    (
        ["training.reference={kind: per_axis_t_sin, amplitudes: [1, 1], omega_ratios: [1]}"],
        "training.reference.omega_ratios",
        "needs 2",
    ),
    (["lqr.Q=[1.0, 1.0, 1.0]"], "lqr.Q", "needs 6 weights"),
]


@pytest.mark.parametrize(("overrides", "key", "fragment"), BAD_PLANAR)
@pytest.mark.parametrize("main", [train_main, evaluate_main], ids=["train", "evaluate"])
def test_bad_planar_config_is_one_line_naming_the_key_exit_2_nothing_written(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    main,
    overrides: list[str],
    key: str,
    fragment: str,
) -> None:
    root = tmp_path / "runs"
    sets = [arg for text in overrides for arg in ("--set", text)]
    code = main([str(PLANAR), "--set", f"output.runs_root={root}", *sets])
    assert_one_line_error(capsys, code, f"{key}:", fragment)
    assert not root.exists()


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        (["gp.optimizer=lbfgs"], "gp.optimizer"),
        (["gp.inducing_points=20"], "gp.inducing_points"),
        (["gp.alpha_kernel={kind: matern}"], "gp.alpha_kernel"),
        (["gp.calibrate_beta=true"], "gp.calibrate_beta"),
    ],
)
def test_gp_settings_the_batched_multi_output_fit_lacks_are_refused_by_train(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], overrides: list[str], key: str
) -> None:
    root = tmp_path / "runs"
    sets = [arg for text in overrides for arg in ("--set", text)]
    code = train_main([str(PLANAR), "--set", f"output.runs_root={root}", *sets])
    assert_one_line_error(capsys, code, f"{key}:", "several flat outputs")
    assert not root.exists()
