"""``AffineMean.from_system(system, output=i)``: flat output i's nominal mean, in gpytorch and
rebuilt by the numpy runtime from the exported spec (against the system's own flat input)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flatgp_torch.gp.means import AffineMean
from flatgp_torch.gp.posterior_file import MeanSpec
from flatgp_torch.gp.prior_mean import resolve_prior_mean, single_query_prior_mean
from flatgp_torch.systems import make_system


@pytest.mark.parametrize("name", ["planar_quadrotor", "two_link_arm"])
def test_each_output_mean_is_that_outputs_nominal_flat_input(name: str) -> None:
    system = make_system(name, None)
    rng = np.random.default_rng(0)
    n, m = system.flat_order, system.num_inputs
    z = rng.normal(0.0, 0.3, (25, n))
    u = rng.normal(0.0, 0.2, (25, m))
    v = system.flat_input(z, u)
    for i in range(system.num_outputs):
        mean = AffineMean.from_system(system, output=i)
        x = torch.as_tensor(np.column_stack([z, u]))
        np.testing.assert_allclose(mean(x).detach().numpy(), v[:, i], rtol=1e-12, atol=1e-12)
        assert mean.spec["output"] == i
        # the runtime rebuilds the same mean from the spec alone (numpy, no torch)
        spec = MeanSpec(kind="affine", constant=0.0, system=mean.spec)
        rebuilt = resolve_prior_mean(spec, None, m)
        alpha, beta = rebuilt(z)
        np.testing.assert_allclose(alpha + np.einsum("ij,ij->i", beta, u), v[:, i], atol=1e-12)
        one = single_query_prior_mean(rebuilt, m)
        alpha0, beta0 = one(z[0].tolist())
        np.testing.assert_allclose(alpha0 + np.dot(beta0, u[0]), v[0, i], atol=1e-12)


def test_a_multi_output_system_needs_an_output_index() -> None:
    system = make_system("planar_quadrotor", None)
    with pytest.raises(ValueError, match=r"output: planar_quadrotor has 2 flat outputs"):
        AffineMean.from_system(system)
    with pytest.raises(ValueError, match=r"output: planar_quadrotor has 2 flat outputs"):
        AffineMean.from_system(system, output=2)
    with pytest.raises(ValueError, match=r"output: quadrotor_1d has one flat output"):
        AffineMean.from_system(make_system("quadrotor_1d", None), output=1)
