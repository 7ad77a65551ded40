"""The numpy block kernels against their closed forms; refusal of bad hyperparameters."""

from __future__ import annotations

import numpy as np
import pytest

from flatgp_torch.gp import np_kernels


@pytest.mark.parametrize("profile", ["rbf", "matern12", "matern32", "matern52"])
def test_numpy_profiles_match_closed_forms(profile):
    r = np.array([0.0, 0.3, 1.0, 2.5])
    expected = {
        "rbf": np.exp(-(r**2) / 2),
        "matern12": np.exp(-r),
        "matern32": (1 + np.sqrt(3) * r) * np.exp(-np.sqrt(3) * r),
        "matern52": (1 + np.sqrt(5) * r + 5 * r**2 / 3) * np.exp(-np.sqrt(5) * r),
    }[profile]
    np.testing.assert_allclose(
        np_kernels.profile_of_squared_distance(profile, r**2), expected, rtol=1e-14
    )


def test_stationary_kernel_rejects_bad_hyperparameters():
    with pytest.raises(ValueError, match="unknown kernel profile 'periodic'; supported: RBFKernel"):
        np_kernels.StationaryKernel("periodic", np.ones(1), 1.0, None)
    with pytest.raises(ValueError, match="lengthscale must be a positive 1-D array"):
        np_kernels.StationaryKernel("rbf", np.array([1.0, -1.0]), 1.0, None)
    with pytest.raises(ValueError, match="outputscale must be finite and > 0"):
        np_kernels.StationaryKernel("rbf", np.ones(1), 0.0, None)


@pytest.mark.parametrize("dims", [[float("inf")], [0.5], [True], ["0"]])
def test_from_spec_refuses_active_dims_that_are_not_integers(dims):
    """A tampered (re-signed) posterior header with ``active_dims: [inf]`` raised OverflowError
    (found by the stress run of the posterior-file fuzz test); it must be a ValueError."""
    kernel = np_kernels.StationaryKernel("rbf", np.ones(2), 1.0, (0, 1))
    spec, tensors = kernel.to_spec("k")
    with pytest.raises(ValueError, match="active_dims must be a list of integers"):
        np_kernels.StationaryKernel.from_spec({**spec, "active_dims": dims}, tensors)
    assert np_kernels.StationaryKernel.from_spec(spec, tensors).active_dims == (0, 1)
