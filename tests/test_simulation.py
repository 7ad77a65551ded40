"""Closed-loop simulation against independent truth: exact feedback linearisation, solve_ivp,
Monte Carlo noise statistics, the estimator protocol, and batch-versus-loop equality."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import solve_continuous_are

from flatgp_torch.config import load_config
from flatgp_torch.control.clf import ClfDesign, lqr_clf
from flatgp_torch.control.controllers import NominalLQR
from flatgp_torch.estimation import FlatStateEKF
from flatgp_torch.references import Reference, Sinusoid, TimeSine
from flatgp_torch.sensors import FlatStateSensor, make_sensor
from flatgp_torch.simulation import Rollout, _stack_values, rk4_step, simulate, simulate_batch
from flatgp_torch.systems import FlatSystem, make_system

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
QUADROTOR_Q = np.diag([20.0, 15.0, 5.0])
RUN = {"duration": 5.0, "control_dt": 0.01, "sim_dt": 0.001}


class FeedbackLinearisingLqr:
    """u = model.inverse(z, v_ref - K e): exact tracking when ``model`` is the true plant."""

    name = "fl_lqr"

    def __init__(self, model: FlatSystem, clf: ClfDesign, log: list[str] | None = None):
        self.model, self.clf, self.log = model, clf, log

    def reset(self) -> None:
        if self.log is not None:
            self.log.append("reset_controller")

    def compute(self, t: float, z_hat: np.ndarray, reference: Reference) -> tuple[float, dict]:
        if self.log is not None:
            self.log.append("compute")
        z_ref, v_ref = reference.flat(t, self.model.flat_order)
        v_des = v_ref - self.clf.K[0] @ (z_hat - z_ref)
        return float(self.model.inverse(z_hat, v_des)), {"v_des": float(v_des), "status": "ok"}


class BatchFeedbackLinearisingLqr(FeedbackLinearisingLqr):
    def compute_batch(self, t: float, z_hat: np.ndarray, references: list[Reference]):
        flats = [reference.flat(t, self.model.flat_order) for reference in references]
        z_ref = np.stack([flat[0] for flat in flats])
        v_des = np.array([flat[1] for flat in flats]) - (z_hat - z_ref) @ self.clf.K[0]
        status = np.array(["ok"] * len(references), dtype=object)
        return self.model.inverse(z_hat, v_des), {"v_des": v_des, "status": status}


class OpenLoop:
    """u_k = signal(t_k), no CLF."""

    def __init__(self, signal: Any):
        self.signal = signal

    def reset(self) -> None:
        pass

    def compute(self, t: float, z_hat: np.ndarray, reference: Reference) -> tuple[float, dict]:
        return float(self.signal(t)), {}


class CopyingEstimator:
    """Protocol stand-in: the estimate is the last finite measurement of the full s = [z, v]."""

    def __init__(self, n: int, log: list[str] | None = None):
        self.n, self.log, self.received, self.v_inputs, self.resets = n, log, [], [], []

    def reset(self, s0: np.ndarray) -> None:
        self.s = np.array(s0, dtype=float)
        self.resets.append(self.s.copy())
        if self.log is not None:
            self.log.append("reset_estimator")

    def update(self, y: np.ndarray) -> bool:
        self.received.append(np.array(y))
        if self.log is not None:
            self.log.append("update")
        if np.any(np.isnan(y)):
            return False
        self.s = np.array(y, dtype=float)
        return True

    def predict(self, v_input: float | None = None) -> None:
        self.v_inputs.append(v_input)
        if self.log is not None:
            self.log.append("predict")

    @property
    def z(self) -> np.ndarray:
        return self.s[: self.n]

    @property
    def v(self) -> float:
        return float(self.s[self.n])


def quadrotor_run(model_variant: str, **overrides: Any) -> Rollout:
    plant = make_system("quadrotor_1d")
    reference = TimeSine(1.0, 1.0)
    controller = FeedbackLinearisingLqr(
        make_system("quadrotor_1d", variant=model_variant), lqr_clf(3, QUADROTOR_Q, 0.1)
    )
    z0 = reference.flat(0.0, 3)[0] + np.array([0.3, -0.2, 0.0])
    return simulate(plant, controller, reference, x0=plant.flat_to_state(z0), **(RUN | overrides))


def test_true_model_feedback_linearisation_tracks_exponentially() -> None:
    """With the true model the error decays from 0.3 to a zero-order-hold residue that is
    first order in control_dt (exact linearisation holds only at the sampling instants)."""
    residues = []
    for control_dt in (0.01, 0.002):
        rollout = quadrotor_run("true", control_dt=control_dt, sim_dt=control_dt / 10)
        error = np.abs(rollout.z_true[:, 0] - rollout.z_ref[:, 0])
        assert error[0] == pytest.approx(0.3)
        residues.append(error[rollout.t >= 4.0].max())
        assert np.all(rollout.clf_condition == 1.0)  # V' = -e'Se <= -c3 V at every sample
        np.testing.assert_allclose(rollout.v_true, rollout.diagnostics["v_des"], atol=1e-9)
    assert residues[0] < 1e-2
    assert residues[0] / residues[1] == pytest.approx(5.0, rel=0.1)


def test_nominal_model_error_is_bounded_but_not_zero() -> None:
    true, nominal = quadrotor_run("true"), quadrotor_run("nominal")
    nominal_error = np.abs(nominal.z_true[:, 0] - nominal.z_ref[:, 0])
    true_error = np.abs(true.z_true[:, 0] - true.z_ref[:, 0])
    assert nominal_error.max() < 1.0
    assert nominal_error[-100:].mean() > 10 * true_error[-100:].mean()
    assert 0.0 < np.mean(nominal.clf_condition) < 1.0


def test_clf_condition_matches_lyapunov_derivative_from_the_plant_dynamics() -> None:
    """The flag against 2 e'P e_dot + c3 V <= 0, built without the flat map psi: z_dot from
    the plant's dynamics through a central-difference Jacobian of state_to_flat, P and c3
    from scipy's CARE, z_ref_dot from the reference's derivatives."""
    rollout = quadrotor_run("nominal")
    plant, reference = make_system("quadrotor_1d"), TimeSine(1.0, 1.0)
    A, B = np.eye(3, k=1), np.eye(3)[:, -1:]
    P = solve_continuous_are(A, B, QUADROTOR_Q, np.array([[0.1]]))
    K = B.T @ P / 0.1
    c3 = np.linalg.eigvalsh(QUADROTOR_Q + 0.1 * K.T @ K)[0] / np.linalg.eigvalsh(P)[-1]
    step = 1e-6
    z_dot = np.empty_like(rollout.z_true)
    for k, (x, u) in enumerate(zip(rollout.x, rollout.u, strict=True)):
        jacobian = np.column_stack(
            [
                (plant.state_to_flat(x + step * d) - plant.state_to_flat(x - step * d)) / (2 * step)
                for d in np.eye(plant.state_dim)
            ]
        )
        z_dot[k] = jacobian @ plant.dynamics(x, u)
    e = rollout.z_true - rollout.z_ref
    e_dot = z_dot - reference.derivatives(rollout.t, 3)[:, 1:]
    v_dot = 2 * np.einsum("ti,ij,tj->t", e, P, e_dot)
    decay = c3 * np.einsum("ti,ij,tj->t", e, P, e)
    margin = v_dot + decay
    decided = np.abs(margin) > 1e-6 * (np.abs(v_dot) + decay)
    assert decided.mean() > 0.99
    np.testing.assert_array_equal(rollout.clf_condition[decided], (margin <= 0)[decided])
    assert 0.05 < rollout.clf_condition.mean() < 0.95


@pytest.mark.parametrize("config_name", ["quadrotor_1d", "pendulum", "flexible_joint"])
def test_shipped_config_training_loop_is_well_conditioned(config_name: str) -> None:
    """The config's feedback-linearising LQR, at its control rate, tracks the training
    reference on the nominal model itself to 0.5% of the reference's peak (only the
    zero-order hold is left: the gains suit the plant's own time scales) and on the true
    plant to 15% (the training data come from a bounded tracking loop).

    Exact flat maps alone do not guarantee this: a stiff flexible joint (I = 0.05, J = 0.02,
    k = 5) with slow gains, whose v = y^(4) ~ 1e1 is the difference of terms ~ 1e4, tracked
    its own model only to 20% and lost the reference on the true plant (90%)."""
    config = load_config(CONFIGS / f"{config_name}.yaml")
    system, training = config.system, config.training
    plant = make_system(system.name, system.true_params)
    nominal = make_system(system.name, system.nominal_params, variant="nominal")
    controller = NominalLQR(nominal, lqr_clf(plant.flat_order, config.lqr.Q, config.lqr.R))
    reference = TimeSine(training.reference.amplitude, training.reference.omega)
    timing = {"duration": training.duration, "control_dt": training.control_dt}
    timing["sim_dt"] = training.sim_dt
    for model, tolerance in ((nominal, 0.005), (plant, 0.15)):
        rollout = simulate(model, controller, reference, **timing)
        error = rollout.z_true[:, 0] - rollout.z_ref[:, 0]
        peak = np.abs(rollout.z_ref[:, 0]).max()
        assert np.sqrt(np.mean(error**2)) < tolerance * peak, model.params


def test_zero_order_hold_rk4_matches_solve_ivp() -> None:
    plant = make_system("pendulum")
    x0 = np.array([0.4, -0.3])

    def signal(t: float) -> float:
        return 2.0 * np.sin(3.0 * t)

    rollout = simulate(
        plant,
        OpenLoop(signal),
        Sinusoid(0.0, 1.0),
        duration=2.0,
        control_dt=0.05,
        sim_dt=0.005,
        x0=x0,
    )
    x, expected = x0, []
    for t in rollout.t:
        expected.append(x)
        held = signal(t)
        step = solve_ivp(
            lambda _, y, held=held: plant.dynamics(y, held),
            (t, t + 0.05),
            x,
            rtol=1e-12,
            atol=1e-12,
        )
        x = step.y[:, -1]
    np.testing.assert_allclose(rollout.x, np.array(expected), atol=1e-8)
    np.testing.assert_allclose(rollout.u, [signal(t) for t in rollout.t])
    assert np.all(np.isnan(rollout.clf_condition))
    assert rollout.measurements.shape == (40, 0) and np.all(np.isnan(rollout.v_hat))
    np.testing.assert_array_equal(rollout.z_hat, rollout.z_true)


def test_rk4_is_fourth_order_on_floats_and_arrays() -> None:
    """Harmonic oscillator x'' = -x from (1, 0): local error O(dt^5) against cos / -sin, and
    the float and array components give identical bits."""

    def oscillator(x: list, u: object) -> list:
        return [x[1], -x[0]]

    errors = []
    for dt in (0.2, 0.1):
        position, velocity = rk4_step(oscillator, [1.0, 0.0], 0.0, dt)
        errors.append(np.hypot(position - np.cos(dt), velocity + np.sin(dt)))
        batch = rk4_step(oscillator, [np.array([1.0, 0.5]), np.array([0.0, 2.0])], 0.0, dt)
        assert (batch[0][0], batch[1][0]) == (position, velocity)
    assert errors[0] / errors[1] == pytest.approx(32.0, rel=0.1)


def test_input_saturation_records_commanded_and_applied() -> None:
    plant = make_system("quadrotor_1d", input_bounds=(-0.3, 0.3))
    rollout = quadrotor_run("nominal", input_bounds=(-0.05, 0.05))
    assert np.all(np.abs(rollout.u) <= 0.05)
    np.testing.assert_array_equal(rollout.u, np.clip(rollout.u_commanded, -0.05, 0.05))
    np.testing.assert_array_equal(rollout.saturated, np.abs(rollout.u_commanded) > 0.05)
    assert rollout.saturated.any() and not rollout.saturated.all()
    # without input_bounds, the plant's own bounds apply
    from_plant = simulate(
        plant,
        OpenLoop(lambda t: 1.0),
        Sinusoid(1.0, 1.0),
        duration=0.1,
        control_dt=0.01,
        sim_dt=0.01,
    )
    np.testing.assert_array_equal(from_plant.u, 0.3)
    assert from_plant.saturated.all()


def test_estimator_protocol_order_and_measured_flat_input() -> None:
    log: list[str] = []
    plant = make_system("quadrotor_1d")
    controller = FeedbackLinearisingLqr(plant, lqr_clf(3, QUADROTOR_Q, 0.1), log)
    estimator = CopyingEstimator(3, log)
    sensor = FlatStateSensor([0, 1, 2, 3], 0.0, n=3)
    rollout = simulate(
        plant,
        controller,
        TimeSine(1.0, 1.0),
        duration=0.5,
        control_dt=0.01,
        sim_dt=0.002,
        sensor=sensor,
        estimator=estimator,
        process_model=plant,
    )
    assert log[:2] == ["reset_controller", "reset_estimator"]
    assert log[2:] == ["update", "compute", "predict"] * 50
    # noise-free full-state sensor: the controller sees the truth, v measured under u_{k-1}
    np.testing.assert_allclose(rollout.z_hat, rollout.z_true, atol=1e-12)
    v_previous = plant.flat_input(rollout.z_true, np.concatenate([[0.0], rollout.u[:-1]]))
    np.testing.assert_allclose(rollout.measurements[:, 3], v_previous, atol=1e-12)
    np.testing.assert_allclose(rollout.v_hat, v_previous, atol=1e-12)
    np.testing.assert_allclose(estimator.v_inputs, rollout.v_true, atol=1e-12)
    assert rollout.updated.all()


def test_estimator_starts_at_the_true_z0_and_the_process_models_flat_input() -> None:
    """s0 = [z(0), psi_hat(z(0), 0)]: psi_hat = alpha_hat(z(0)) of the nominal model when it is
    the process model, the true plant's alpha(z(0)) without one."""
    plant, nominal = make_system("quadrotor_1d"), make_system("quadrotor_1d", variant="nominal")
    x0 = np.array([0.2, -0.1, 0.3])
    z0 = plant.state_to_flat(x0)
    sensor = FlatStateSensor([0, 1, 2, 3], 0.0, n=3)  # what CopyingEstimator needs
    run = {"duration": 0.01, "control_dt": 0.01, "sim_dt": 0.01, "x0": x0, "sensor": sensor}
    for process_model, model in ((nominal, nominal), (None, plant)):
        estimator = CopyingEstimator(3)
        simulate(
            plant,
            OpenLoop(np.cos),
            TimeSine(1.0, 1.0),
            estimator=estimator,
            process_model=process_model,
            **run,
        )
        (s0,) = estimator.resets
        np.testing.assert_allclose(s0[:3], z0, rtol=1e-14)
        assert s0[3] == pytest.approx(float(model.alpha(z0)), rel=1e-12)
    assert float(nominal.alpha(z0)) != pytest.approx(float(plant.alpha(z0)), rel=1e-3)


def test_noise_seed_and_dropout_pass_through() -> None:
    plant = make_system("pendulum")
    sensor = FlatStateSensor([0, 1, 2], [0.01, 0.05, 0.1], n=2, dropout=0.3)
    kwargs = {"duration": 20.0, "control_dt": 0.01, "sim_dt": 0.01, "sensor": sensor}
    controller = OpenLoop(lambda t: np.sin(t))
    estimator = CopyingEstimator(2)
    rollout = simulate(plant, controller, Sinusoid(0.0, 1.0), estimator=estimator, seed=3, **kwargs)
    dropped = np.isnan(rollout.measurements[:, 0])
    assert abs(dropped.mean() - 0.3) < 4 * np.sqrt(0.21 / 2000)
    np.testing.assert_array_equal(rollout.updated, ~dropped)
    np.testing.assert_array_equal(np.array(estimator.received), rollout.measurements)
    noise = rollout.measurements[~dropped, :2] - rollout.z_true[~dropped]
    np.testing.assert_allclose(noise.std(axis=0), sensor.noise_std[:2], rtol=0.1)
    again = simulate(plant, controller, Sinusoid(0.0, 1.0), seed=3, **kwargs)
    other = simulate(plant, controller, Sinusoid(0.0, 1.0), seed=4, **kwargs)
    np.testing.assert_array_equal(again.measurements, rollout.measurements)
    assert not np.allclose(np.nan_to_num(other.measurements), np.nan_to_num(rollout.measurements))


def test_diagnostics_are_stacked_per_key() -> None:
    class Varying(OpenLoop):
        def compute(self, t: float, z_hat: np.ndarray, reference: Reference):
            extra = {"slack": 1.0} if t > 0.045 else {}
            return 0.0, {"status": "solved", "fallback": t < 0.02, **extra}

    rollout = simulate(
        make_system("pendulum"),
        Varying(None),
        Sinusoid(0.0, 1.0),
        duration=0.1,
        control_dt=0.01,
        sim_dt=0.01,
    )
    d = rollout.diagnostics
    assert list(d["status"]) == ["solved"] * 10
    np.testing.assert_array_equal(d["fallback"], [True, True] + [False] * 8)
    np.testing.assert_array_equal(d["slack"], [np.nan] * 5 + [1.0] * 5)


def test_batch_equals_loop() -> None:
    plant = make_system("quadrotor_1d", input_bounds=(-0.4, 0.4))
    clf = lqr_clf(3, QUADROTOR_Q, 0.1)
    nominal = make_system("quadrotor_1d", variant="nominal")
    references = [TimeSine(1.0, 1.0), Sinusoid(0.5, 2.0), Sinusoid(1.0, 0.5, offset=0.2)]
    x0 = np.array([[0.1, 0.0, 0.0], [0.0, 0.5, 0.1], [-0.2, 0.0, -0.1]])
    sensor = FlatStateSensor([0, 1, 2, 3], [0.01, 0.02, 0.05, 0.1], n=3, dropout=0.2)
    run = {"duration": 1.0, "control_dt": 0.02, "sim_dt": 0.005, "sensor": sensor}
    for controller_type in (FeedbackLinearisingLqr, BatchFeedbackLinearisingLqr):
        batch = simulate_batch(
            plant,
            controller_type(nominal, clf),
            references,
            x0=x0,
            estimators=[CopyingEstimator(3) for _ in references],
            seeds=[5, 6, 7],
            **run,
        )
        for i, rollout in enumerate(batch):
            single = simulate(
                plant,
                FeedbackLinearisingLqr(nominal, clf),
                references[i],
                x0=x0[i],
                estimator=CopyingEstimator(3),
                seed=5 + i,
                **run,
            )
            fields = ("x", "z_true", "v_true", "u", "u_commanded", "saturated", "z_hat")
            fields += ("clf_condition", "measurements")
            for field in fields:
                # a single rollout is integrated on floats, a batch on arrays: same bits
                # (the batched stand-in controller's own arithmetic is ordered differently)
                if controller_type is FeedbackLinearisingLqr:
                    np.testing.assert_array_equal(getattr(rollout, field), getattr(single, field))
                else:
                    np.testing.assert_allclose(
                        getattr(rollout, field), getattr(single, field), rtol=1e-12, atol=1e-14
                    )
            np.testing.assert_allclose(
                rollout.diagnostics["v_des"], single.diagnostics["v_des"], rtol=1e-12
            )
            assert list(rollout.diagnostics["status"]) == list(single.diagnostics["status"])
        assert any(rollout.saturated.any() for rollout in batch)
    shared = simulate_batch(
        plant,
        OpenLoop(np.cos),
        TimeSine(1.0, 1.0),
        seeds=[0, 1],
        duration=0.1,
        control_dt=0.01,
        sim_dt=0.01,
    )
    assert len(shared) == 2
    np.testing.assert_array_equal(shared[0].x, shared[1].x)


def test_invalid_arguments() -> None:
    plant, controller, reference = make_system("pendulum"), OpenLoop(np.sin), Sinusoid(1.0, 1.0)
    with pytest.raises(
        ValueError, match=r"control_dt \(0.01\) must be an integer multiple of sim_dt \(0.003\)"
    ):
        simulate(plant, controller, reference, duration=1.0, control_dt=0.01, sim_dt=0.003)
    with pytest.raises(ValueError, match=r"duration .* must be an integer multiple of control_dt"):
        simulate(plant, controller, reference, duration=1.005, control_dt=0.01, sim_dt=0.001)
    with pytest.raises(ValueError, match="sim_dt must be finite and > 0"):
        simulate(plant, controller, reference, duration=1.0, control_dt=0.01, sim_dt=0.0)
    with pytest.raises(
        ValueError, match=r"x0 must be 2 finite values per rollout, got shape \(3,\)"
    ):
        simulate(
            plant, controller, reference, duration=1.0, control_dt=0.01, sim_dt=0.01, x0=[0, 0, 0]
        )
    with pytest.raises(ValueError, match="estimator needs a sensor"):
        simulate(
            plant,
            controller,
            reference,
            duration=1.0,
            control_dt=0.01,
            sim_dt=0.01,
            estimator=CopyingEstimator(2),
        )
    with pytest.raises(TypeError, match="reference must be a Reference"):
        simulate(plant, controller, "sin", duration=1.0, control_dt=0.01, sim_dt=0.01)
    with pytest.raises(ValueError, match="non-finite input"):
        simulate(
            plant, OpenLoop(lambda t: np.nan), reference, duration=1.0, control_dt=0.01, sim_dt=0.01
        )
    with pytest.raises(ValueError, match="disagree on the batch size"):
        simulate_batch(
            plant,
            controller,
            [reference] * 2,
            seeds=[1, 2, 3],
            duration=1.0,
            control_dt=0.01,
            sim_dt=0.01,
        )
    with pytest.raises(ValueError, match="needs a per-rollout argument"):
        simulate_batch(plant, controller, reference, duration=1.0, control_dt=0.01, sim_dt=0.01)


ROLLOUT_ARRAYS = ("t", "x", "z_true", "v_true", "z_ref", "v_ref", "u", "u_commanded", "saturated")
ROLLOUT_ARRAYS += ("measurements", "z_hat", "v_hat", "updated", "clf_condition")


def assert_same_rollout(a: Rollout, b: Rollout) -> None:
    """Every array of two rollouts, diagnostics included, bit for bit (NaN equal to NaN); the
    controller's wall time ``solve_time_s`` only in its shape."""
    for field in ROLLOUT_ARRAYS:
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    assert list(a.diagnostics) == list(b.diagnostics)
    for key, value in a.diagnostics.items():
        if key == "solve_time_s":
            assert value.shape == b.diagnostics[key].shape
            continue
        assert value.dtype == b.diagnostics[key].dtype, key
        np.testing.assert_array_equal(value, b.diagnostics[key], err_msg=key)


def assert_same_filter(a: FlatStateEKF, b: FlatStateEKF) -> None:
    np.testing.assert_array_equal(a.s, b.s)
    np.testing.assert_array_equal(a.P, b.P)
    assert a.skipped_updates == b.skipped_updates
    assert a.state.last_v_input == b.state.last_v_input


EKF_LOOPS = {
    "quadrotor, full flat state": (
        "quadrotor_1d",
        {"kind": "flat_state", "indices": [0, 1, 2, 3], "noise_std": [1e-3, 1e-2, 0.1, 1.0]},
        [TimeSine(1.0, 1.0), Sinusoid(0.5, 2.0), Sinusoid(1.0, 0.5, offset=0.2)],
    ),
    "pendulum, tip position": (
        "pendulum",
        {"kind": "pendulum_tip", "noise_std": [1e-3, 2e-3]},
        [Sinusoid(0.3, 1.0), Sinusoid(0.2, 2.0), Sinusoid(0.4, 0.5, offset=0.1)],
    ),
}


def _ekf_loop(case: str, nominal_input: bool):
    name, sensor_spec, references = EKF_LOOPS[case]
    plant = make_system(name)
    nominal = make_system(name, variant="nominal")
    n = plant.flat_order
    clf = lqr_clf(n, np.diag([20.0, 15.0, 5.0][:n]), 0.1)
    sensor = make_sensor({**sensor_spec, "dropout": 0.2}, plant)
    x0 = np.array([plant.flat_to_state(r.flat(0.0, n)[0] + 0.05 * (i + 1)) for i, r in
                   enumerate(references)])  # fmt: skip

    def ekf(q: float) -> FlatStateEKF:  # a fresh sensor per filter, as the pipeline builds them
        return FlatStateEKF(n, 0.01, make_sensor({**sensor_spec, "dropout": 0.2}, plant),
                            process_noise=q)  # fmt: skip

    run = {
        "duration": 2.0, "control_dt": 0.01, "sim_dt": 0.002, "sensor": sensor,
        "process_model": nominal if nominal_input else None,
    }  # fmt: skip
    return plant, NominalLQR(nominal, clf), references, x0, ekf, run


@pytest.mark.parametrize("nominal_input", [False, True], ids=["no-input", "nominal-input"])
@pytest.mark.parametrize("case", list(EKF_LOOPS))
def test_batched_ekf_rollouts_equal_lone_rollouts_bit_for_bit(case, nominal_input):
    """The EKF of a batched rollout is stepped with the other rows' filters, that of a lone
    rollout alone: every number of the rollout and of the filter's final state is the same,
    in any batch composition (reordered, mixed with a non-EKF estimator)."""
    plant, controller, references, x0, ekf, run = _ekf_loop(case, nominal_input)
    seeds, densities = [5, 6, 7], [10.0, 100.0, 30.0]
    filters = [ekf(q) for q in densities]
    batch = simulate_batch(
        plant, controller, references, x0=x0, estimators=filters, seeds=seeds, **run
    )
    for i, rollout in enumerate(batch):
        alone = ekf(densities[i])
        single = simulate(plant, controller, references[i], x0=x0[i], estimator=alone,
                          seed=seeds[i], **run)  # fmt: skip
        assert_same_rollout(rollout, single)
        assert_same_filter(filters[i], alone)
        assert 0 < filters[i].skipped_updates < rollout.t.size  # dropouts were skipped
    order = [2, 0, 1]
    mixed = [ekf(densities[i]) for i in order]
    if case.startswith("quadrotor"):  # the full flat state is what CopyingEstimator needs
        mixed.insert(1, CopyingEstimator(3))
    rows = order[:1] * (len(mixed) - 2) + order[1:]  # the stand-in copies rollout 2's arguments
    again = simulate_batch(
        plant, controller, [references[i] for i in rows], x0=x0[rows], estimators=mixed,
        seeds=[seeds[i] for i in rows], **run,
    )  # fmt: skip
    for position, i in enumerate(rows):
        if isinstance(mixed[position], FlatStateEKF):
            assert_same_rollout(again[position], batch[i])
            assert_same_filter(mixed[position], filters[i])


def test_online_ekf_agrees_with_the_offline_filterpy_pass():
    """The loop's batched EKF against FlatStateEKF.run (filterpy) on the recorded samples and
    the applied inputs, nominal input on."""
    plant, controller, references, x0, ekf, run = _ekf_loop("quadrotor, full flat state", True)
    rollouts = simulate_batch(plant, controller, references, x0=x0,
                              estimators=[ekf(10.0) for _ in references], seeds=[1, 2, 3], **run)  # fmt: skip
    nominal = run["process_model"]
    for rollout in rollouts:
        offline = ekf(10.0)
        z0 = rollout.z_true[0]
        offline.reset(np.append(z0, nominal.flat_input(z0, 0.0)))
        result = offline.run(rollout.measurements, process_model=nominal, inputs=rollout.u)
        scale = np.max(np.abs(result.s), axis=0)
        np.testing.assert_allclose(
            rollout.z_hat / scale[:3], result.z / scale[:3], rtol=0, atol=1e-11
        )
        np.testing.assert_allclose(
            rollout.v_hat / scale[3], result.v / scale[3], rtol=0, atol=1e-11
        )
        np.testing.assert_array_equal(rollout.updated, result.updated)


class StandInSensor:
    """A duck-typed sensor with one-state ``h``/``jacobian``/``measure`` only (no batch)."""

    def __init__(self) -> None:
        self.dim, self.noise_std, self.dropout = 1, np.array([1e-3]), 0.0

    def h(self, s: np.ndarray) -> np.ndarray:
        assert s.shape == (4,)
        return s[:1].copy()

    def jacobian(self, s: np.ndarray) -> np.ndarray:
        assert s.shape == (4,)
        return np.eye(4)[:1]

    def measure(self, s_true: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self.h(s_true) + self.noise_std * rng.standard_normal(1)


def test_a_sensor_without_batches_still_closes_the_loop():
    """Not a Sensor: measured row by row, its filter stepped alone (filterpy), the same as the
    offline pass bit for bit."""
    plant, nominal = make_system("quadrotor_1d"), make_system("quadrotor_1d", variant="nominal")
    sensor = StandInSensor()
    filters = [FlatStateEKF(3, 0.01, sensor, process_noise=10.0) for _ in range(2)]
    rollouts = simulate_batch(
        plant, NominalLQR(nominal, lqr_clf(3, QUADROTOR_Q, 0.1)), [TimeSine(1.0, 1.0)] * 2,
        duration=0.5, control_dt=0.01, sim_dt=0.01, sensor=sensor, estimators=filters,
        seeds=[0, 1],
    )  # fmt: skip
    for rollout in rollouts:
        offline = FlatStateEKF(3, 0.01, sensor, process_noise=10.0)
        offline.reset(np.append(rollout.z_true[0], plant.flat_input(rollout.z_true[0], 0.0)))
        np.testing.assert_array_equal(rollout.z_hat, offline.run(rollout.measurements).z)


class VaryingController(OpenLoop):
    """Diagnostics that come and go, per-channel arrays, strings, None inside object arrays and
    numeric arrays of several dtypes, all from one row-wise rule."""

    def compute(self, t: float, z_hat: np.ndarray, reference: Reference):
        diagnostics = self.diagnostics(t, z_hat[None])
        return float(np.sin(t)), {key: value[0] for key, value in diagnostics.items()}

    @staticmethod
    def diagnostics(t: float, z_hat: np.ndarray) -> dict[str, np.ndarray]:
        rows = z_hat.shape[0]
        diagnostics = {
            "value": z_hat[:, 0] * 2.0,
            "count": (z_hat[:, 0] > 0).astype(int) + round(100 * t),
            "flag": z_hat[:, 0] > 0,
            "channels": np.stack([z_hat[:, 0], -z_hat[:, 0]], axis=1),
            "status": np.array(["ok" if t < 0.05 else "late"] * rows, dtype=object),
            "maybe": np.array([1.5 if t > 0.03 else None] * rows, dtype=object),
        }
        if t > 0.045:
            diagnostics["late_key"] = np.full(rows, t)
        return diagnostics


class VaryingBatchController(VaryingController):
    def compute_batch(self, t: float, z_hat: np.ndarray, references: list[Reference]):
        return np.full(z_hat.shape[0], np.sin(t)), self.diagnostics(t, z_hat)


def test_batched_diagnostics_equal_the_per_rollout_ones():
    plant = make_system("pendulum")
    references = [Sinusoid(0.3, 1.0), Sinusoid(-0.2, 2.0)]
    x0 = np.array([[0.1, 0.0], [-0.1, 0.0]])
    run = {"duration": 0.1, "control_dt": 0.01, "sim_dt": 0.01}
    batch = simulate_batch(plant, VaryingBatchController(None), references, x0=x0, **run)
    for i, rollout in enumerate(batch):
        single = simulate(plant, VaryingController(None), references[i], x0=x0[i], **run)
        assert_same_rollout(rollout, single)
    d = batch[1].diagnostics
    assert d["channels"].shape == (10, 2) and d["count"].dtype.kind == "i"
    assert d["flag"].dtype == object  # numpy.bool_ scalars are not numbers to _stack_values
    assert list(d["status"][4:6]) == ["ok", "late"]
    np.testing.assert_array_equal(d["late_key"][:5], np.nan)
    np.testing.assert_array_equal(d["maybe"][:4], np.nan)


def _reference_stack(values: list[Any]) -> np.ndarray:
    """The stacking rule spelled out: numeric (numbers, or numeric arrays of one shape) with
    None as NaN, else an object array."""
    present = [v for v in values if v is not None]
    numeric = (
        all(
            (v.dtype.kind in "biuf")
            if isinstance(v, np.ndarray)
            else isinstance(v, (int, float, np.number))
            for v in present
        )
        and len({np.shape(v) for v in present}) <= 1
    )
    if not numeric:
        return np.asarray(values, dtype=object)
    fill = np.full(np.shape(present[0]), np.nan) if present else np.nan
    return np.asarray([fill if v is None else v for v in values])


@pytest.mark.parametrize(
    "values",
    [
        [1.0, 2.5, np.float64(3.0)],
        [True, False, None],
        [1, None, 3],
        [np.int64(2), 1.5],
        [None, None],
        [np.True_, np.False_],
        ["solved", None, "fallback"],
        [np.array([1.0, 2.0]), None, np.array([3.0, 4.0])],
        [np.array([1.0, 2.0]), np.array([1.0])],
        [1.0, "x"],
        [np.array([True, False]), np.array([False, False])],
    ],
)
def test_diagnostic_values_stack_by_the_rule(values):
    got, expected = _stack_values(values), _reference_stack(values)
    assert got.dtype == expected.dtype and got.shape == expected.shape
    if got.dtype != object:
        np.testing.assert_array_equal(got, expected)  # NaN where NaN
    for a, b in zip(got, expected, strict=True):
        assert type(a) is type(b)
        if got.dtype == object:
            np.testing.assert_array_equal(a, b)
