"""The closed-loop simulator for m > 1 inputs and p > 1 flat outputs (planar quadrotor, arm).

Truth: the plant's own flat maps evaluated on the recorded states, a hand-written RK4 of the
vector field under the held input, and the CLF condition recomputed from its definition.
"""

from __future__ import annotations

import numpy as np
import pytest

from flatgp_torch.control.clf import lqr_clf
from flatgp_torch.references import Circle, FigureEight
from flatgp_torch.simulation import simulate, simulate_batch
from flatgp_torch.systems.base import check_input_bounds
from flatgp_torch.systems.planar_quadrotor import PlanarQuadrotor
from flatgp_torch.systems.two_link_arm import TwoLinkArm


class TrueInverse:
    """Feedback linearisation with a given model, the CLF outer loop; a test double."""

    def __init__(self, model, clf):
        self.model, self.clf = model, clf

    def reset(self):
        pass

    def compute(self, t, z, reference):
        z_ref, v_ref = reference.flat(t, self.clf.flat_orders)
        terms = self.clf.terms(z - z_ref, v_ref)
        return self.model.inverse(z, terms.v_nom), {"v_des": terms.v_nom, "step": float(t)}


def _clf(plant):
    return lqr_clf(plant.flat_orders, np.ones(plant.flat_order) * 10.0, 0.1)


@pytest.mark.parametrize("plant", [PlanarQuadrotor(), TwoLinkArm()], ids=lambda p: p.name)
def test_shapes_and_recorded_quantities(plant):
    clf = _clf(plant)
    reference = Circle(0.3, 1.0)
    rollout = simulate(
        plant, TrueInverse(plant, clf), reference, duration=0.5, control_dt=0.01, sim_dt=0.002
    )
    steps, m, p = 50, plant.num_inputs, plant.num_outputs
    assert rollout.u.shape == rollout.u_commanded.shape == rollout.saturated.shape == (steps, m)
    assert rollout.v_true.shape == rollout.v_ref.shape == rollout.v_hat.shape == (steps, p)
    assert rollout.z_true.shape == rollout.z_ref.shape == (steps, plant.flat_order)
    assert rollout.diagnostics["v_des"].shape == (steps, p)
    np.testing.assert_allclose(rollout.z_true, plant.state_to_flat(rollout.x), rtol=0, atol=0)
    np.testing.assert_allclose(rollout.v_true, plant.flat_input(rollout.z_true, rollout.u))
    z_ref, v_ref = reference.flat(rollout.t, plant.flat_orders)
    np.testing.assert_array_equal(rollout.z_ref, z_ref)
    np.testing.assert_array_equal(rollout.v_ref, v_ref)
    # the true inverse makes v = v_nom, so condition (7) holds at every step
    np.testing.assert_allclose(rollout.v_true, rollout.diagnostics["v_des"], rtol=1e-9, atol=1e-9)
    assert rollout.clf_condition.tolist() == [1.0] * steps


def _rk4(plant, x, u, dt, substeps):
    """A plain RK4 of plant.dynamics on numpy arrays (independent of integrate_hold)."""
    for _ in range(substeps):
        k1 = plant.dynamics(x, u)
        k2 = plant.dynamics(x + 0.5 * dt * k1, u)
        k3 = plant.dynamics(x + 0.5 * dt * k2, u)
        k4 = plant.dynamics(x + dt * k3, u)
        x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def test_per_channel_saturation_and_integration():
    plant = PlanarQuadrotor()
    clf = _clf(plant)
    bounds = [(-0.5, 0.5), None]
    rollout = simulate(
        plant, TrueInverse(PlanarQuadrotor(PlanarQuadrotor.NOMINAL_PARAMS), clf),
        FigureEight(1.0, 0.5, 2.0), duration=0.4, control_dt=0.02, sim_dt=0.005, input_bounds=bounds,
    )  # fmt: skip
    np.testing.assert_array_equal(rollout.u[:, 0], np.clip(rollout.u_commanded[:, 0], -0.5, 0.5))
    np.testing.assert_array_equal(rollout.u[:, 1], rollout.u_commanded[:, 1])
    np.testing.assert_array_equal(rollout.saturated, rollout.u != rollout.u_commanded)
    assert rollout.saturated[:, 0].any() and not rollout.saturated[:, 1].any()
    for k in range(len(rollout.t) - 1):
        x_next = _rk4(plant, rollout.x[k], rollout.u[k], 0.005, 4)
        np.testing.assert_allclose(rollout.x[k + 1], x_next, rtol=1e-12, atol=1e-12)


def test_clf_condition_from_its_definition():
    plant = TwoLinkArm()
    clf = _clf(plant)
    nominal = TwoLinkArm(TwoLinkArm.NOMINAL_PARAMS)
    rollout = simulate(
        plant, TrueInverse(nominal, clf), Circle(0.4, 2.0), duration=1.0, control_dt=0.01,
        sim_dt=0.002,
    )  # fmt: skip
    e = rollout.z_true - rollout.z_ref
    v_dot = []
    for k in range(len(rollout.t)):
        e_dot = np.empty(plant.flat_order)
        start = 0
        for output, order in enumerate(plant.flat_orders):
            e_dot[start : start + order - 1] = e[k, start + 1 : start + order]
            e_dot[start + order - 1] = rollout.v_true[k, output] - rollout.v_ref[k, output]
            start += order
        v_dot.append(2.0 * e[k] @ clf.P @ e_dot + clf.c3 * e[k] @ clf.P @ e[k])
    v_dot = np.array(v_dot)
    clear = np.abs(v_dot) > 1e-6
    assert clear.sum() > 50
    np.testing.assert_array_equal(rollout.clf_condition[clear], (v_dot[clear] <= 0).astype(float))
    assert 0.0 < rollout.clf_condition.mean() < 1.0  # the wrong nominal model violates it at times


def test_batch_equals_single_runs():
    plant = TwoLinkArm()
    clf = _clf(plant)
    references = [Circle(0.3, 1.0), FigureEight(0.2, 0.1, 1.5)]
    controller = TrueInverse(TwoLinkArm(TwoLinkArm.NOMINAL_PARAMS), clf)
    kwargs = {"duration": 0.3, "control_dt": 0.01, "sim_dt": 0.005}
    batch = simulate_batch(plant, controller, references, **kwargs)
    for reference, rollout in zip(references, batch, strict=True):
        single = simulate(plant, controller, reference, **kwargs)
        np.testing.assert_allclose(rollout.x, single.x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(rollout.u, single.u, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(
    ("bounds", "match"),
    [
        ([(-1.0, 1.0)], r"one \(u_min, u_max\) pair or None per input"),
        ([(1.0, -1.0), None], r"input_bounds\[0\]"),
        ([None, (0.0, float("nan"))], r"input_bounds\[1\]"),
        ([None, 3.0], r"input_bounds\[1\]"),
    ],
)
def test_bad_multi_input_bounds_raise(bounds, match):
    with pytest.raises(ValueError, match=match):
        check_input_bounds(bounds, 2)
    with pytest.raises(ValueError, match=match):
        PlanarQuadrotor(input_bounds=bounds)


def test_multi_input_bounds_normalised():
    assert check_input_bounds([None, (-1, 2)], 2) == ((-np.inf, np.inf), (-1.0, 2.0))
    assert PlanarQuadrotor(input_bounds=None).input_bounds is None
    assert check_input_bounds((-1, 1)) == (-1.0, 1.0)
