"""The CLF of block-diagonal integrator chains (p flat outputs) against independent truth.

Truth: scipy's CARE solved on the full (n, n) / (n, p) system built here by hand, the SISO
designs of each chain, and finite differences of V along the true error dynamics.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from flatgp_torch.control.clf import integrator_chain, lqr_clf

DESIGNS = [
    ((3, 3), [20.0, 15.0, 5.0, 20.0, 15.0, 5.0], 0.1),
    ((2, 2), [4.0, 1.0, 9.0, 2.0], [0.5, 2.0]),
    ((1, 3, 2), np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]), 1.0),
]


def _chains_by_hand(orders):
    """The block-diagonal chains written out entry by entry (independent of integrator_chain)."""
    n = sum(orders)
    a, b = np.zeros((n, n)), np.zeros((n, len(orders)))
    row = 0
    for output, order in enumerate(orders):
        for k in range(order - 1):
            a[row + k, row + k + 1] = 1.0
        b[row + order - 1, output] = 1.0
        row += order
    return a, b


@pytest.fixture(params=DESIGNS, ids=lambda d: "+".join(map(str, d[0])))
def design(request):
    orders, q, r = request.param
    return orders, np.diag(q) if np.ndim(q) == 1 else np.asarray(q), r, lqr_clf(orders, q, r)


def test_chains_and_shapes(design):
    orders, _, _, clf = design
    a, b = _chains_by_hand(orders)
    np.testing.assert_array_equal(clf.A, a)
    np.testing.assert_array_equal(clf.B, b)
    np.testing.assert_array_equal(integrator_chain(orders)[1], b)
    assert clf.p == len(orders) and clf.n == sum(orders) and clf.flat_orders == orders
    assert clf.K.shape == (len(orders), sum(orders)) and clf.PB.shape == (sum(orders), len(orders))


def test_riccati_solution_is_scipys_on_the_full_system(design):
    orders, q, r, clf = design
    a, b = _chains_by_hand(orders)
    r_matrix = np.diag(np.broadcast_to(np.asarray(r, dtype=float), (len(orders),)))
    p = scipy.linalg.solve_continuous_are(a, b, q, r_matrix)
    np.testing.assert_allclose(clf.P, p, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(clf.K, np.linalg.solve(r_matrix, b.T @ p), rtol=1e-10, atol=1e-10)
    residual = a.T @ clf.P + clf.P @ a - clf.P @ b @ clf.K + q
    assert np.max(np.abs(residual)) < 1e-9 * max(1.0, np.max(np.abs(p)))
    s = q + clf.K.T @ r_matrix @ clf.K
    assert clf.c3 == pytest.approx(np.linalg.eigvalsh(s)[0] / np.linalg.eigvalsh(p)[-1])
    assert np.max(np.linalg.eigvals(a - b @ clf.K).real) < 0.0


def test_diagonal_weights_give_the_siso_design_per_output(design):
    orders, q, r, clf = design
    weights = np.broadcast_to(np.asarray(r, dtype=float), (len(orders),))
    start = 0
    for order, weight in zip(orders, weights, strict=True):
        block = slice(start, start + order)
        siso = lqr_clf(order, q[block, block], weight)
        np.testing.assert_allclose(clf.P[block, block], siso.P, rtol=1e-9, atol=1e-12)
        off_block = np.delete(clf.P[block], np.arange(start, start + order), axis=1)
        np.testing.assert_allclose(off_block, 0.0, atol=1e-9)
        start += order


def test_vdot_identity_by_finite_differences(design, rng):
    r"""V(e(t)) along de/dt = A e + B (v - v_ref) with v held: dV/dt = -e'Se + 2 w.(v - v_nom)."""
    _, _, _, clf = design
    for _ in range(5):
        e = rng.normal(size=clf.n)
        v_ref = rng.normal(size=clf.p)
        v = rng.normal(size=clf.p) * 3.0
        terms = clf.terms(e, v_ref)
        flow = np.block([[clf.A, clf.B @ (v - v_ref)[:, None]], [np.zeros((1, clf.n + 1))]])

        def lyapunov(t, e=e, flow=flow):
            return clf.lyapunov((scipy.linalg.expm(flow * t) @ np.append(e, 1.0))[:-1])

        step = 1e-5
        derivative = (lyapunov(step) - lyapunov(-step)) / (2 * step)
        identity = -e @ clf.S @ e + 2.0 * terms.w @ (v - terms.v_nom)
        assert derivative == pytest.approx(identity, rel=1e-6, abs=1e-6)
        assert terms.h == pytest.approx(e @ (clf.S - clf.c3 * clf.P) @ e)
        np.testing.assert_allclose(terms.w, clf.B.T @ clf.P @ e)
        np.testing.assert_allclose(terms.v_nom, v_ref - clf.K @ e)
        np.testing.assert_allclose(clf.v_nominal(e, v_ref), terms.v_nom)
        np.testing.assert_allclose(clf.w(e), terms.w)
        e_dot = clf.A @ e + clf.B @ (v - v_ref)
        gap = 2.0 * terms.w @ (v - terms.v_nom) - terms.h  # = dV/dt + c3 V by the identity
        if abs(gap) > 1e-8:
            assert bool(clf.decrease_holds(e, e_dot)) == (gap < 0.0)


def test_one_output_as_a_sequence_is_the_scalar_design():
    scalar = lqr_clf(3, [20.0, 15.0, 5.0], 0.1)
    sequence = lqr_clf((3,), [20.0, 15.0, 5.0], 0.1)
    np.testing.assert_array_equal(scalar.P, sequence.P)
    e = np.array([0.1, -0.2, 0.3])
    assert tuple(scalar.terms(e, 0.5))[1:] == tuple(sequence.terms(e, 0.5))[1:]
    assert isinstance(sequence.terms(e, 0.5).w, float)
    assert scalar.reference_orders == 3


@pytest.mark.parametrize(
    ("orders", "r", "match"),
    [
        ((3, 3), [1.0, 2.0, 3.0], "R must be"),
        ((3, 3), [[1.0, 2.0], [2.0, 1.0]], "positive definite"),
        ((3, 0), 1.0, "n must be"),
        ((), 1.0, "n must be"),
    ],
)
def test_bad_multi_output_designs_raise(orders, r, match):
    with pytest.raises(ValueError, match=match):
        lqr_clf(orders, np.ones(max(sum(orders), 1)), r)
