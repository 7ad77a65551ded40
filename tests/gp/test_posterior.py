"""The numpy posterior runtime: queries against gpytorch's own predictions, loading, round-off."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import safetensors.numpy
import torch
from gpytorch.means import ConstantMean

from flatgp_torch._array import SCALAR_MATH
from flatgp_torch._psd import project_psd, project_psd_2x2
from flatgp_torch.gp.export import export_posterior
from flatgp_torch.gp.means import AffineMean
from flatgp_torch.gp.np_kernels import StationaryKernel
from flatgp_torch.gp.posterior import AffinePosterior, load_posterior
from flatgp_torch.systems import make_system
from tests.helpers.gp_models import assert_matches_gpytorch, block, gpytorch_predict, make_model
from tests.helpers.no_torch import run_without_torch


@pytest.mark.parametrize(("m", "num_train"), [(1, 60), (2, 60), (1, 600)])
def test_single_queries_match_gpytorch(m, num_train, tmp_path):
    """The one-query path (per control step; dense and TRMM products) against gpytorch."""
    rng = np.random.default_rng(100 * m + num_train)
    model = make_model(rng, m=m, N=num_train, mean=ConstantMean())
    posterior = load_posterior(export_posterior(model, tmp_path / "p.safetensors"))
    z = rng.uniform(-2.5, 2.5, (8, 2))
    u = rng.uniform(-2, 2, (8, m))
    mean_ref, var_ref = gpytorch_predict(model, z, u)
    for i in range(8):
        c, sigma = posterior.affine_form(z[i])
        assert c.shape == (m + 1,) and sigma.shape == (m + 1, m + 1)
        np.testing.assert_array_equal(sigma, sigma.T)
        u_bar = np.concatenate([[1.0], u[i]])
        np.testing.assert_allclose(c @ u_bar, mean_ref[i], rtol=1e-8, atol=1e-10)
        np.testing.assert_allclose(u_bar @ sigma @ u_bar, var_ref[i], rtol=1e-8, atol=1e-10)


def test_affine_mean_rebuilt_from_system_spec(tmp_path, rng):
    nominal = make_system("quadrotor_1d", variant="nominal")
    model = make_model(rng, n=3, mean=AffineMean.from_system(nominal))
    model.train_inputs[0][:, 1:3] *= 0.3  # keep the pitch of the nominal model inside its domain
    model.set_train_data(model.train_inputs[0], model.train_targets, strict=True)
    posterior = load_posterior(export_posterior(model, tmp_path / "p.safetensors"))
    assert posterior.metadata["mean"]["spec"]["system"] == "quadrotor_1d"
    assert_matches_gpytorch(model, posterior, rng)


def _spec_free_affine_mean() -> tuple[AffineMean, object]:
    def alpha_hat(z):
        return torch.sin(z[..., 0]) - 0.5 * z[..., 1]

    def beta_hat(z):
        return torch.stack([1.0 + 0.1 * z[..., 0] ** 2, torch.cos(z[..., 1])], dim=-1)

    def numpy_prior_mean(z):
        return np.sin(z[:, 0]) - 0.5 * z[:, 1], np.stack(
            [1.0 + 0.1 * z[:, 0] ** 2, np.cos(z[:, 1])], -1
        )

    return AffineMean(alpha_hat, beta_hat, num_inputs=2), numpy_prior_mean


def test_affine_mean_without_spec_needs_prior_mean(tmp_path, rng):
    mean, numpy_prior_mean = _spec_free_affine_mean()
    model = make_model(rng, m=2, mean=mean)
    path = export_posterior(model, tmp_path / "p.safetensors")
    with pytest.raises(ValueError, match=r"p\.safetensors.*no system spec.*prior_mean=fn"):
        load_posterior(path)
    with pytest.raises(ValueError, match="does not reproduce the exported"):
        load_posterior(path, prior_mean=lambda z: (np.zeros(len(z)), np.zeros((len(z), 2))))
    with pytest.raises(ValueError, match=r"must return alpha \(B,\) and beta \(B, 2\)"):
        load_posterior(path, prior_mean=lambda z: (np.zeros(len(z)), np.zeros(len(z))))
    posterior = load_posterior(path, prior_mean=numpy_prior_mean)
    assert_matches_gpytorch(model, posterior, rng)


def test_prior_mean_refused_for_zero_mean(tmp_path, rng):
    path = export_posterior(make_model(rng), tmp_path / "p.safetensors")
    with pytest.raises(
        ValueError, match="prior_mean was given but the exported prior mean is zero"
    ):
        load_posterior(path, prior_mean=lambda z: (np.zeros(len(z)), np.zeros((len(z), 1))))


def test_gammas_match_gpytorch_at_three_inputs(tmp_path, rng):
    model = make_model(rng, n=3, mean=ConstantMean(), beta_kernel=block(2.5, 3, True))
    posterior = load_posterior(export_posterior(model, tmp_path / "p.safetensors"))
    z = rng.uniform(-2, 2, (25, 3))
    (m_lo, v_lo), (m_0, v_0), (m_hi, v_hi) = (
        gpytorch_predict(model, z, np.full((25, 1), u)) for u in (-1.0, 0.0, 1.0)
    )
    expected = np.stack(
        [m_0, (m_hi - m_lo) / 2, v_0, (v_hi - v_lo) / 2, (v_hi + v_lo) / 2 - v_0], axis=-1
    )
    gammas = posterior.gammas(z)
    assert gammas.shape == (25, 5)
    np.testing.assert_allclose(gammas, expected, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(posterior.gammas(z[7]), expected[7], rtol=1e-7, atol=1e-9)


def _large_case(N: int, tmp_path: Path) -> None:
    rng = np.random.default_rng(N)
    model = make_model(rng, n=2, N=N, beta_kernel=block(1.5, 2, True))
    model.likelihood.noise = 1e-2
    posterior = load_posterior(export_posterior(model, tmp_path / "p.safetensors"))
    assert_matches_gpytorch(model, posterior, rng, batch=200)


def test_matches_gpytorch_above_default_cholesky_size(tmp_path):
    _large_case(900, tmp_path)  # > 800: gpytorch's default would switch to CG here


@pytest.mark.slow
def test_matches_gpytorch_at_2000_points(tmp_path):
    _large_case(2000, tmp_path)


@pytest.fixture
def exported(tmp_path) -> Path:
    return export_posterior(make_model(np.random.default_rng(5), N=30), tmp_path / "p.safetensors")


@pytest.mark.parametrize("m", [1, 2])
def test_predict_of_several_chunks_matches_gpytorch(m, tmp_path):
    """``predict`` of one input per query (one factor product of the combined kernel vector per
    query), over more queries than one chunk holds, against gpytorch; and against the quadratic
    form of the affine form at each query."""
    rng = np.random.default_rng(40 + m)
    model = make_model(rng, m=m, N=30, mean=ConstantMean())
    posterior = load_posterior(export_posterior(model, tmp_path / "p.safetensors"))
    batch = 2 * posterior._chunk_rows() + 17
    z, u = rng.uniform(-2.5, 2.5, (batch, 2)), rng.uniform(-2, 2, (batch, m))
    mean_ref, var_ref = gpytorch_predict(model, z, u)
    mean, var = posterior.predict(z, u)
    np.testing.assert_allclose(mean, mean_ref, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(var, var_ref, rtol=1e-8, atol=1e-10)
    c, sigma = posterior.affine_form(z)
    u_bar = np.concatenate([np.ones((batch, 1)), u], axis=1)
    np.testing.assert_allclose(mean, np.einsum("bi,bi->b", c, u_bar), rtol=1e-12, atol=1e-12)
    form_var = np.einsum("bi,bij,bj->b", u_bar, sigma, u_bar)
    np.testing.assert_allclose(var, form_var, rtol=1e-9, atol=1e-12 * np.abs(sigma).max())


def test_query_validation_and_broadcasting(exported):
    posterior = load_posterior(exported)
    z = np.random.default_rng(1).uniform(-1, 1, (4, 2))
    mean_b, var_b = posterior.predict(z, 0.7)
    assert mean_b.shape == var_b.shape == (4,)
    mean_u, var_u = posterior.predict(z[0], np.array([[0.7], [-0.2]]))
    assert mean_u.shape == (2,)
    np.testing.assert_allclose([mean_u[0], var_u[0]], [mean_b[0], var_b[0]], rtol=1e-12)
    for state in (z[0], z[:1]):  # one state, several inputs, either shape
        mean_k, var_k = posterior.predict(state, np.array([0.7, -0.2, 1.5]))
        assert mean_k.shape == var_k.shape == (3,)
        np.testing.assert_allclose([mean_k[0], var_k[0]], [mean_b[0], var_b[0]], rtol=1e-12)
    with pytest.raises(ValueError):  # 4 states against 3 inputs do not broadcast
        posterior.predict(z, np.array([0.7, -0.2, 1.5]))
    c, sigma = posterior.affine_form(z)
    assert c.shape == (4, 2) and sigma.shape == (4, 2, 2)
    np.testing.assert_array_equal(sigma, np.swapaxes(sigma, -1, -2))
    with pytest.raises(
        ValueError, match=r"z must have shape \(n,\) or \(B, n\) with n=2, got \(3,\)"
    ):
        posterior.affine_form(np.zeros(3))
    with pytest.raises(ValueError, match="z contains NaN"):
        posterior.affine_form(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="trailing axis of length m=1"):
        posterior.predict(z, np.zeros((4, 2)))


def test_sigma_is_psd_at_training_points_with_tiny_noise(tmp_path, rng):
    model = make_model(rng, N=80)
    model.likelihood.noise_covar.raw_noise_constraint.lower_bound.fill_(1e-12)
    model.likelihood.noise = 1e-10
    posterior = load_posterior(export_posterior(model, tmp_path / "p.safetensors"))
    z_train = model.train_inputs[0][:, :2].numpy()
    batch = posterior.affine_form(z_train)[1]
    single = np.stack([posterior.affine_form(z)[1] for z in z_train])  # the per-step path
    for sigma in (batch, single):
        assert np.all(sigma[:, 0, 0] >= 0) and np.all(sigma[:, 1, 1] >= 0)
        scale = np.abs(sigma).max(axis=(1, 2))
        assert np.all(np.linalg.eigvalsh(sigma)[:, 0] >= -1e-15 * scale)
    assert np.all(posterior.predict(z_train, rng.uniform(-3, 3, (80, 1)))[1] >= 0)


def eigen_projection(sigma):
    """Independent truth: V max(Lambda, 0) V^T from numpy's eigen-decomposition."""
    values, vectors = np.linalg.eigh(sigma)
    return (vectors * np.maximum(values, 0.0)[..., None, :]) @ np.swapaxes(vectors, -1, -2)


def random_symmetric_2x2(rng, count):
    """Eigenvalues of mixed signs and magnitudes (down to round-off size), random rotations."""
    values = rng.choice([-1.0, 1.0], (count, 2)) * 10.0 ** rng.uniform(-17, 1, (count, 2))
    values[: count // 4, 0] = 0.0  # exactly singular ones too
    angles = rng.uniform(0, np.pi, count)
    rotations = np.stack(
        [
            np.stack([np.cos(angles), -np.sin(angles)], -1),
            np.stack([np.sin(angles), np.cos(angles)], -1),
        ],
        axis=-2,
    )
    sigma = (rotations * values[:, None, :]) @ np.swapaxes(rotations, -1, -2)
    return 0.5 * (sigma + np.swapaxes(sigma, -1, -2))


def test_2x2_projection_is_the_eigen_projection_for_floats_and_arrays():
    sigma = random_symmetric_2x2(np.random.default_rng(5), 2000)
    truth = eigen_projection(sigma)
    projected = project_psd(sigma.copy())
    scale = np.abs(sigma).max(axis=(1, 2))[:, None, None]
    assert np.all(np.abs(projected - truth) <= 1e-14 * scale)
    floats = np.array([project_psd_2x2(s[0, 0], s[0, 1], s[1, 1], SCALAR_MATH) for s in sigma])
    np.testing.assert_array_equal(floats, projected[:, [0, 0, 1], [0, 1, 1]])
    assert np.all(np.linalg.eigvalsh(projected)[:, 0] >= -1e-15 * scale[:, 0, 0])


def test_projection_leaves_psd_matrices_unchanged_and_removes_round_off():
    tiny = 1e-17
    two = np.array(
        [
            [[1.0, 0.5], [0.5, 1.0]],
            [[1.0, 2.0], [2.0, 4.0]],  # singular: lambda_- = 0 exactly
            [[-tiny, tiny], [tiny, 4.0]],
            [[-1.0, 0.0], [0.0, -2.0]],
        ]
    )
    projected = project_psd(two.copy())
    np.testing.assert_array_equal(projected[:2], two[:2])
    np.testing.assert_allclose(projected[2], [[0.0, 0.0], [0.0, 4.0]], rtol=0, atol=1e-16)
    np.testing.assert_array_equal(projected[3], np.zeros((2, 2)))
    rng = np.random.default_rng(2)
    basis = np.linalg.qr(rng.standard_normal((3, 3)))[0]
    definite = basis @ np.diag([2.0, 1.0, 0.5]) @ basis.T
    singular = basis @ np.diag([2.0, 1.0, 0.0]) @ basis.T
    indefinite = basis @ np.diag([2.0, 1.0, -1e-14]) @ basis.T
    both = project_psd(np.stack([definite, indefinite]))
    np.testing.assert_array_equal(both[0], definite)
    assert np.linalg.eigvalsh(both[1]).min() >= -1e-15
    np.testing.assert_allclose(both[1], singular, atol=1e-13)


def test_load_and_query_without_torch(tmp_path, rng):
    model = make_model(rng, mean=ConstantMean())
    path = export_posterior(model, tmp_path / "p.safetensors")
    z = rng.uniform(-2, 2, (6, 2))
    code = f"""
import flatgp_torch
posterior = flatgp_torch.load_posterior({str(path)!r})
result = posterior.gammas({z.tolist()!r}).tolist()
"""
    gammas = np.array(run_without_torch(code))
    mean_0, var_0 = gpytorch_predict(model, z, np.zeros((6, 1)))
    np.testing.assert_allclose(gammas[:, 0], mean_0, rtol=1e-8)
    np.testing.assert_allclose(gammas[:, 2], var_0, rtol=1e-8)


def test_gammas_refuse_multiple_inputs(tmp_path, rng):
    posterior = load_posterior(export_posterior(make_model(rng, m=2), tmp_path / "p.safetensors"))
    assert isinstance(posterior, AffinePosterior)
    with pytest.raises(
        ValueError, match="gammas are defined for num_inputs == 1, this posterior has 2"
    ):
        posterior.gammas(np.zeros(2))


def test_only_the_lower_triangle_of_the_factor_is_read(exported):
    posterior = load_posterior(exported)
    tensors = safetensors.numpy.load_file(exported)
    factor = tensors["cholesky_factor"] + np.triu(np.full((30, 30), 5.0), 1)
    kernels = [
        StationaryKernel.from_spec(spec, tensors)
        for spec in [posterior.metadata["kernel"]["alpha"], *posterior.metadata["kernel"]["beta"]]
    ]
    garbled = AffinePosterior(
        train_inputs=tensors["train_inputs"],
        weights=tensors["weights"],
        cholesky_factor=factor,
        alpha_kernel=kernels[0],
        beta_kernels=kernels[1:],
        num_inputs=1,
    )
    z = np.random.default_rng(3).uniform(-2, 2, (5, 2))
    for got, expected in zip(garbled.affine_form(z), posterior.affine_form(z), strict=True):
        np.testing.assert_array_equal(got, expected)
