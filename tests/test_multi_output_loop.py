"""Closed loops of the multi-input controllers on the planar quadrotor and the two-link arm.

The posterior is a "perfect" test double: its affine form is the TRUE plant's alpha(z), beta(z)
with zero variance, so the learning controllers know the plant exactly and must track as well as
feedback linearisation with the true model, and better than with the (wrong) nominal model.
"""

from __future__ import annotations

import numpy as np
import pytest

from flatgp_torch.control import lqr_clf, make_controller
from flatgp_torch.references import Circle, FigureEight
from flatgp_torch.simulation import simulate
from flatgp_torch.systems.planar_quadrotor import PlanarQuadrotor
from flatgp_torch.systems.two_link_arm import TwoLinkArm


class PerfectPosterior:
    """affine_form(z) = the true plant's [alpha_i, beta_i] per output, Sigma = 0."""

    def __init__(self, plant):
        self.plant = plant
        self.num_inputs, self.num_outputs = plant.num_inputs, plant.num_outputs

    def affine_form(self, z):
        c = np.concatenate([np.asarray(self.plant.alpha(z))[:, None], self.plant.beta(z)], axis=1)
        width = self.num_inputs + 1
        return c, np.zeros((self.num_outputs, width, width))


CASES = {
    "planar_quadrotor": (PlanarQuadrotor, Circle(1.0, 1.0), [20.0, 15.0, 5.0]),
    "two_link_arm": (TwoLinkArm, FigureEight(0.4, 0.3, 1.5), [20.0, 5.0]),
}


def _run(case, name, model=None, control_dt=0.01, **params):
    plant_cls, reference, q = CASES[case]
    plant = plant_cls()
    clf = lqr_clf(plant.flat_orders, q * plant.num_outputs, 0.1)
    controller = make_controller(
        name, clf=clf, nominal=model, posterior=PerfectPosterior(plant), **params
    )
    z0 = reference.flat(0.0, plant.flat_orders)[0] + 0.05  # start off the reference
    rollout = simulate(
        plant, controller, reference, duration=6.0, control_dt=control_dt, sim_dt=control_dt / 5,
        x0=plant.flat_to_state(z0),
    )  # fmt: skip
    position = rollout.z_true[:, plant.output_indices] - rollout.z_ref[:, plant.output_indices]
    settled = rollout.t >= 3.0  # after the initial offset's transient
    return rollout, np.sqrt(np.mean(np.sum(position[settled] ** 2, axis=1))), controller


@pytest.mark.parametrize("case", CASES)
def test_true_model_feedback_linearisation_tracks(case):
    plant_cls = CASES[case][0]
    outputs = list(plant_cls().output_indices)
    errors = []
    for control_dt in (0.01, 0.005):
        rollout, rms, controller = _run(case, "nominal_lqr", plant_cls(), control_dt)
        last_second = round(1.0 / control_dt)
        final = rollout.z_true[-last_second:, outputs] - rollout.z_ref[-last_second:, outputs]
        errors.append(np.max(np.abs(final)))
        assert controller.fallback_count == 0 and rms < 5e-3
        assert rollout.clf_condition.mean() > 0.99
    # the 0.05 initial offset decays to the sampled-data error of the zero-order hold alone:
    # first order in the control period, no model error left
    assert errors[0] < 5e-3
    assert errors[0] / errors[1] == pytest.approx(2.0, rel=0.1)


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("method", ["exact", "clarabel"])
def test_socp_with_the_true_model_beats_nominal_lqr(case, method):
    plant_cls = CASES[case][0]
    _, rms_nominal, _ = _run(case, "nominal_lqr", model=plant_cls(plant_cls.NOMINAL_PARAMS))
    rollout, rms_socp, controller = _run(case, "socp", method=method)
    _, rms_true, _ = _run(case, "nominal_lqr", model=plant_cls())
    assert rms_socp < 0.5 * rms_nominal
    assert rms_socp == pytest.approx(rms_true, rel=0.05)
    assert controller.fallback_count == 0
    assert rollout.u.shape == (600, 2) and rollout.diagnostics["slack"].shape == (600,)


@pytest.mark.parametrize("case", CASES)
def test_least_squares_controllers_with_the_true_model_track(case):
    plant_cls = CASES[case][0]
    _, rms_true, _ = _run(case, "nominal_lqr", model=plant_cls())
    for name, params in (("closed_form", {}), ("constrained_qp", {"method": "exact"})):
        _, rms, controller = _run(case, name, **params)
        assert rms == pytest.approx(rms_true, rel=1e-3), name
        assert controller.fallback_count == 0
