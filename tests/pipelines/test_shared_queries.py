"""SharedQueries: one batched query per step answers each rollout's query as the posterior itself
(and gpytorch) would, falls back to the posterior for any other state, and batches only the rows
that query."""

from __future__ import annotations

import numpy as np
import pytest

from flatgp_torch.gp.export import export_posterior
from flatgp_torch.gp.multi_output_posterior import MultiOutputPosterior
from flatgp_torch.gp.posterior import load_posterior
from flatgp_torch.pipelines.shared_queries import SharedQueries
from tests.helpers.gp_models import gpytorch_predict, make_model


class CountingPosterior:
    """A posterior that records the states it is asked about."""

    def __init__(self, posterior) -> None:
        self.posterior = posterior
        self.num_inputs = posterior.num_inputs
        self.calls: list[tuple[int, ...]] = []

    def affine_form(self, z):
        self.calls.append(np.shape(z))
        return self.posterior.affine_form(z)


@pytest.fixture(scope="module", params=[1, 2], ids=["m1", "m2"])
def posterior(request, tmp_path_factory):
    rng = np.random.default_rng(request.param)
    model = make_model(rng, n=3, m=request.param, N=80)
    path = tmp_path_factory.mktemp("shared") / "p.safetensors"
    return model, load_posterior(export_posterior(model, path))


def _states(rng, batch: int) -> np.ndarray:
    return rng.uniform(-2.0, 2.0, (batch, 3))


def test_each_row_gets_the_posterior_s_own_affine_form(posterior, rng) -> None:
    model, exact = posterior
    shared = SharedQueries(exact)
    rows = [shared.row(i) for i in range(6)]
    for _ in range(3):  # several steps: the rows that queried are batched again
        z_hat = _states(rng, 6)
        shared.prepare(z_hat)
        for row, z in zip(rows, z_hat, strict=True):
            c, sigma = row.affine_form(z.copy())  # equal values, another array
            c_one, sigma_one = exact.affine_form(z)
            np.testing.assert_allclose(c, c_one, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(sigma, sigma_one, rtol=1e-9, atol=1e-12)
            u = rng.uniform(-1.0, 1.0, exact.num_inputs)
            u_bar = np.concatenate([[1.0], u])
            mean, var = gpytorch_predict(model, z[None], u[None])
            np.testing.assert_allclose(c @ u_bar, mean[0], rtol=1e-8, atol=1e-10)
            np.testing.assert_allclose(u_bar @ sigma @ u_bar, var[0], rtol=1e-8, atol=1e-10)
    assert rows[0].num_inputs == exact.num_inputs and rows[0].num_outputs == 1


def test_a_state_other_than_the_prepared_one_is_asked_of_the_posterior(posterior, rng) -> None:
    _, exact = posterior
    counting = CountingPosterior(exact)
    shared = SharedQueries(counting)
    row = shared.row(0)
    z_hat = _states(rng, 1)
    shared.prepare(z_hat)
    other = z_hat[0] + 1e-9
    assert counting.calls == [(1, 3)]
    np.testing.assert_array_equal(row.affine_form(other).c, exact.affine_form(other).c)
    assert counting.calls == [(1, 3), (3,)]
    fresh = SharedQueries(exact).row(0)  # no step prepared: the posterior itself
    np.testing.assert_array_equal(fresh.affine_form(other).c, exact.affine_form(other).c)


def test_only_rows_that_queried_and_have_finite_states_are_batched(posterior, rng) -> None:
    _, exact = posterior
    counting = CountingPosterior(exact)
    shared = SharedQueries(counting)
    rows = [shared.row(i) for i in range(4)]
    z_hat = _states(rng, 4)
    z_hat[2, 1] = np.nan  # a rollout whose state is lost: its controller does not decide
    shared.prepare(z_hat)  # first step: every finite row
    assert counting.calls == [(3, 3)]
    for index in (0, 3):
        c, _ = rows[index].affine_form(z_hat[index])
        np.testing.assert_allclose(c, exact.affine_form(z_hat[index]).c, rtol=1e-12, atol=1e-12)
    shared.prepare(_states(rng, 4))  # the rows that queried at the last step
    assert counting.calls == [(3, 3), (2, 3)]
    shared.prepare(_states(rng, 4))  # nobody queried: no query at all
    assert counting.calls == [(3, 3), (2, 3)]
    shared.reset()  # a new rollout: every row again
    shared.prepare(_states(rng, 4))
    assert counting.calls[-1] == (4, 3)


def test_a_multi_output_posterior_s_rows_are_its_own_affine_forms(tmp_path, rng) -> None:
    """p = 2 outputs of m = 2 inputs: each row is ``c (p, m + 1)``, ``Sigma (p, m + 1, m + 1)``
    as the multi-output posterior gives it for that state alone."""
    outputs = []
    for k in range(2):
        model = make_model(np.random.default_rng(10 + k), n=3, m=2, N=50)
        outputs.append(load_posterior(export_posterior(model, tmp_path / f"p{k}.safetensors")))
    posterior = MultiOutputPosterior(outputs)
    shared = SharedQueries(posterior)
    rows = [shared.row(i) for i in range(5)]
    assert rows[0].num_outputs == 2 and rows[0].num_inputs == 2
    z_hat = _states(rng, 5)
    shared.prepare(z_hat)
    for row, z in zip(rows, z_hat, strict=True):
        c, sigma = row.affine_form(z)
        c_one, sigma_one = posterior.affine_form(z)
        assert c.shape == (2, 3) and sigma.shape == (2, 3, 3)
        np.testing.assert_allclose(c, c_one, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(sigma, sigma_one, rtol=1e-9, atol=1e-12)
