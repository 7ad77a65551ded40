"""Tests of the Riccati CLF design against independent truth (CARE residual, expm simulation)."""

from __future__ import annotations

import doctest

import numpy as np
import pytest
import scipy.linalg

from flatgp_torch.control import clf as clf_module
from flatgp_torch.control.clf import integrator_chain, lqr_clf

PAPER_Q = (20.0, 15.0, 5.0)
PAPER_R = 0.1
DESIGNS = [
    (3, np.diag(PAPER_Q), PAPER_R),
    (1, [[2.0]], 0.5),
    (2, [[3.0, 0.5], [0.5, 1.0]], 2.0),
    (4, [1.0, 2.0, 3.0, 4.0], 0.01),
]


@pytest.fixture(params=DESIGNS, ids=lambda d: f"n{d[0]}")
def design(request):
    n, q, r = request.param
    return lqr_clf(n, q, r)


def test_docstring_example():
    assert doctest.testmod(clf_module).failed == 0


def test_integrator_chain_is_the_flat_model():
    a, b = integrator_chain(3)
    z = np.array([1.0, 2.0, 3.0])
    np.testing.assert_array_equal(a @ z + b[:, 0] * 7.0, [2.0, 3.0, 7.0])


def test_riccati_residual_and_gain(design):
    a, b, p, q, r = design.A, design.B, design.P, design.Q, design.R
    residual = a.T @ p + p @ a - p @ b @ np.linalg.solve(r, b.T @ p) + q
    assert np.max(np.abs(residual)) < 1e-10 * max(1.0, np.max(np.abs(p)))
    np.testing.assert_allclose(design.K, b.T @ p / r[0, 0], rtol=1e-13)
    np.testing.assert_allclose(design.S, q + design.K.T @ r @ design.K, rtol=1e-13)
    assert np.linalg.eigvalsh(p)[0] > 0.0
    assert design.c3 == pytest.approx(np.linalg.eigvalsh(design.S)[0] / np.linalg.eigvalsh(p)[-1])


def test_closed_loop_is_hurwitz(design):
    assert np.max(np.linalg.eigvals(design.A - design.B @ design.K).real) < 0.0


def test_lyapunov_decrease_along_nominal_closed_loop(design, rng):
    """V(e(t)) <= exp(-c3 t) V(e0) and dV/dt <= -c3 V on the exact (expm) closed-loop solution."""
    closed_loop = design.A - design.B @ design.K
    times = np.linspace(0.0, 5.0, 101)
    e0 = rng.normal(size=(20, design.n))
    trajectory = np.stack([e0 @ scipy.linalg.expm(closed_loop * t).T for t in times])
    v = design.lyapunov(trajectory)
    assert np.all(v <= np.exp(-design.c3 * times)[:, None] * v[0] * (1 + 1e-10) + 1e-300)
    e_dot = trajectory @ closed_loop.T
    assert np.all(design.decrease_holds(trajectory, e_dot, tol=1e-12 * v.max()))
    # The flat input of the closed loop is the nominal one, so the filter condition holds, h >= 0.
    assert np.all(design.h(trajectory) >= -1e-12 * v.max())


def test_filter_identity(design, rng):
    """-e'Se + 2 w (v - v_nom) = 2 e'P (A e + B (v - v_ref)) for every e, v, v_ref."""
    e = rng.normal(size=(50, design.n))
    v = rng.normal(size=50)
    v_ref = rng.normal(size=50)
    lhs = -np.einsum("bi,ij,bj->b", e, design.S, e) + 2 * design.w(e) * (
        v - design.v_nominal(e, v_ref)
    )
    e_dot = e @ design.A.T + design.B[:, 0] * (v - v_ref)[:, None]
    rhs = 2 * np.einsum("bi,ij,bj->b", e, design.P, e_dot)
    np.testing.assert_allclose(lhs, rhs, rtol=1e-10, atol=1e-10)
    # h is the margin of that identity: the decrease condition <=> 2 w (v - v_nom) <= h.
    holds = design.decrease_holds(e, e_dot)
    margin = design.h(e) - 2 * design.w(e) * (v - design.v_nominal(e, v_ref))
    decided = np.abs(margin) > 1e-9
    np.testing.assert_array_equal(holds[decided], (margin >= 0)[decided])


def test_decrease_condition_at_a_known_margin(design, rng):
    r"""Hand-built e_dot = a e + q with e'Pq = 0 gives V' = 2a V exactly: choosing
    a = (-c3 V + delta) / (2 V) puts V' at a margin delta above -c3 V."""
    e = rng.normal(size=design.n)
    p_e = design.P @ e
    q = rng.normal(size=design.n)
    q -= (q @ p_e) / (p_e @ p_e) * p_e  # P-orthogonal to e: changes nothing in V'
    lyapunov = float(e @ p_e)
    decay = design.c3 * lyapunov
    scale = 2.0 * decay  # |V'| + c3 V at this margin, to first order
    for relative_margin in (1e-6, -1e-6):
        delta = relative_margin * lyapunov
        e_dot = (-decay + delta) / (2.0 * lyapunov) * e + q
        assert bool(design.decrease_holds(e, e_dot)) is (delta < 0)
        if delta > 0:
            assert design.decrease_holds(e, e_dot, tol=2.0 * delta)
            assert not design.decrease_holds(e, e_dot, tol=0.5 * delta)
            assert design.decrease_holds(e, e_dot, rtol=2.0 * delta / scale)
            assert not design.decrease_holds(e, e_dot, rtol=0.5 * delta / scale)
    for bad in ({"tol": -1e-9}, {"rtol": np.nan}):
        with pytest.raises(ValueError, match=f"{next(iter(bad))} must be finite and >= 0"):
            design.decrease_holds(e, e, **bad)


def test_vectorised_shapes_match_single_errors(design, rng):
    e = rng.normal(size=(4, 3, design.n))
    for method in (design.lyapunov, design.w, design.h):
        batched = method(e)
        assert batched.shape == (4, 3)
        assert batched[2, 1] == pytest.approx(float(method(e[2, 1])), rel=1e-14)
    assert design.v_nominal(e, 0.5).shape == (4, 3)
    np.testing.assert_array_equal(design.error(e, np.zeros(design.n)), e)


def test_diagonal_and_full_q_agree():
    np.testing.assert_allclose(
        lqr_clf(3, PAPER_Q, PAPER_R).P, lqr_clf(3, np.diag(PAPER_Q), [[PAPER_R]]).P
    )


def test_design_is_immutable():
    design = lqr_clf(3, PAPER_Q, PAPER_R)
    with pytest.raises(ValueError):
        design.P[0, 0] = 1.0


@pytest.mark.parametrize(
    ("n", "q", "r", "match"),
    [
        (0, [1.0], 1.0, "n must be"),
        (2.0, [1.0, 1.0], 1.0, "n must be"),
        (2, [1.0, 1.0, 1.0], 1.0, "Q must be"),
        (2, [[1.0, 0.2], [0.3, 1.0]], 1.0, "symmetric"),
        (2, [[1.0, 2.0], [2.0, 1.0]], 1.0, "positive definite"),
        (2, [1.0, 0.0], 1.0, "positive definite"),
        (2, [1.0, np.nan], 1.0, "finite"),
        (2, [1.0, 1.0], 0.0, "R must be positive"),
        (2, [1.0, 1.0], [1.0, 2.0], "R must be a positive scalar"),
    ],
)
def test_bad_weights_raise(n, q, r, match):
    with pytest.raises(ValueError, match=match):
        lqr_clf(n, q, r)


def test_bad_error_shape_raises():
    design = lqr_clf(3, PAPER_Q, PAPER_R)
    with pytest.raises(ValueError, match=r"e must have shape \(\.\.\., 3\)"):
        design.w(np.zeros(2))


def test_terms_are_the_clf_quantities_of_one_error(design, rng):
    """The per-step (v_nom, w, h) against the definitions written out from K, P, B, S and c3."""
    for _ in range(20):
        e = rng.normal(size=design.n)
        v_ref = float(rng.normal())
        terms = design.terms(e, v_ref)
        assert terms.e is e
        v_nom, w, h = terms.v_nom, terms.w, terms.h
        assert all(type(value) is float for value in (v_nom, w, h))
        scale = 1.0 + float(np.abs(e) @ np.abs(design.P) @ np.abs(e))
        assert v_nom == pytest.approx(v_ref - float(design.K[0] @ e), rel=1e-13, abs=1e-13)
        assert w == pytest.approx(
            float(e @ design.P @ design.B[:, 0]), rel=1e-13, abs=1e-13 * scale
        )
        expected_h = float(e @ design.S @ e) - design.c3 * float(e @ design.P @ e)
        assert h == pytest.approx(expected_h, rel=1e-12, abs=1e-12 * scale)


def test_derived_matrices_are_read_only_and_h_is_psd(design):
    for matrix in (design.PB, design.H):
        with pytest.raises(ValueError):
            matrix[0] = 1.0
    eigenvalues = np.linalg.eigvalsh(design.H)
    assert eigenvalues[0] >= -1e-12 * eigenvalues[-1]  # c3 = lambda_min(S) / lambda_max(P)
