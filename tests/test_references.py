"""References: closed-form derivatives against finite differences, and spec errors."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flatgp_torch.references import (
    Circle,
    FigureEight,
    PerAxisReference,
    PerAxisTimeSine,
    Reference,
    Sinusoid,
    SmoothStep,
    SumOfSines,
    TabulatedReference,
    TimeSine,
    make_reference,
)
from tests.helpers.budget import examples

ORDER = 5  # n + 1 for the fourth-order flexible joint


def assert_derivatives_match_finite_differences(
    reference: Reference, times: np.ndarray, step: float = 1e-3
) -> None:
    """Each derivative k + 1 equals the 4th-order central difference of derivative k."""
    d = reference.derivatives(times, ORDER + 1)

    def at(offset: float) -> np.ndarray:
        return reference.derivatives(times + offset * step, ORDER + 1)

    numeric = (at(-2) - 8 * at(-1) + 8 * at(1) - at(2)) / (12 * step)
    scale = 1.0 + np.abs(d[..., 1:]).max(axis=0)  # per derivative order
    np.testing.assert_allclose(numeric[..., :-1] / scale, d[..., 1:] / scale, rtol=0, atol=1e-6)


finite = st.floats(-3.0, 3.0, allow_nan=False)
frequency = st.floats(0.1, 3.0)


@settings(max_examples=examples(30), deadline=None)
@given(amplitude=finite, omega=frequency, phase=finite, offset=finite)
def test_sinusoid_matches_finite_differences(amplitude, omega, phase, offset) -> None:
    reference = Sinusoid(amplitude, omega, phase, offset)
    assert_derivatives_match_finite_differences(reference, np.linspace(-2.0, 6.0, 17))
    t = 0.7
    assert reference.derivatives(t, 0)[0] == pytest.approx(
        offset + amplitude * math.sin(omega * t + phase), abs=1e-12
    )


@settings(max_examples=examples(30), deadline=None)
@given(amplitude=finite, omega=frequency)
def test_time_sine_matches_finite_differences(amplitude, omega) -> None:
    reference = TimeSine(amplitude, omega)
    assert_derivatives_match_finite_differences(reference, np.linspace(0.0, 8.0, 17))
    t = 1.3
    assert reference.derivatives(t, 0)[0] == pytest.approx(amplitude * t * math.sin(omega * t))


@settings(max_examples=examples(30), deadline=None)
@given(
    terms=st.lists(st.tuples(finite, frequency, finite), min_size=1, max_size=4),
    offset=finite,
)
def test_sum_of_sines_is_the_sum_of_its_sinusoids(terms, offset) -> None:
    amplitudes, omegas, phases = (list(column) for column in zip(*terms, strict=True))
    reference = SumOfSines(amplitudes, omegas, phases, offset)
    times = np.linspace(-1.0, 5.0, 13)
    assert_derivatives_match_finite_differences(reference, times)
    parts = sum(Sinusoid(a, w, p).derivatives(times, ORDER) for a, w, p in terms)
    parts[:, 0] += offset
    np.testing.assert_allclose(reference.derivatives(times, ORDER), parts, atol=1e-12)


@settings(max_examples=examples(30), deadline=None)
@given(
    height=finite,
    start=finite,
    duration=st.floats(0.5, 4.0),
    offset=finite,
    smoothness=st.integers(ORDER + 1, 8),
)
def test_smooth_step_matches_finite_differences(
    height, start, duration, offset, smoothness
) -> None:
    reference = SmoothStep(height, start, duration, offset, smoothness)
    # interior points and points outside the transition (away from the two knots)
    inner = start + duration * np.linspace(0.05, 0.95, 9)
    outer = np.array([start - 1.0, start + duration + 1.0])
    times = np.concatenate([inner, outer])
    assert_derivatives_match_finite_differences(reference, times, step=1e-3 * duration)


def test_smooth_step_boundary_values_and_continuity() -> None:
    m = 4
    reference = SmoothStep(height=2.0, start=1.0, duration=2.0, offset=-1.0, smoothness=m)
    d = reference.derivatives(np.array([0.0, 1.0, 3.0, 5.0]), m)
    np.testing.assert_allclose(d[:, 0], [-1.0, -1.0, 1.0, 1.0], atol=1e-14)
    np.testing.assert_allclose(d[:, 1:], 0.0, atol=1e-12)
    # derivatives up to order m are continuous across the knots: one-sided limits agree
    for knot in (1.0, 3.0):
        left, right = reference.derivatives(np.array([knot - 1e-9, knot + 1e-9]), m)
        np.testing.assert_allclose(left, right, atol=1e-6)
    t = np.linspace(1.0, 3.0, 201)
    assert np.all(np.diff(reference.derivatives(t, 0)[:, 0]) >= 0)  # monotone transition
    assert reference.derivatives(2.0, 0)[0] == pytest.approx(0.0)  # symmetric about the middle


def test_flat_splits_state_and_input() -> None:
    reference = TimeSine(1.0, 1.0)
    t = np.linspace(0.0, 5.0, 11)
    z_ref, v_ref = reference.flat(t, 3)
    d = reference.derivatives(t, 3)
    assert z_ref.shape == (11, 3) and v_ref.shape == (11,)
    np.testing.assert_array_equal(z_ref, d[:, :3])
    np.testing.assert_array_equal(v_ref, d[:, 3])
    z0, v0 = reference.flat(2.0, 2)
    assert z0.shape == (2,) and v0.shape == ()
    # the paper's A t sin(w t): y'' = 2 A w cos(w t) - A w^2 t sin(w t)
    assert d[4, 2] == pytest.approx(2 * math.cos(2.0) - 2.0 * math.sin(2.0))


def test_make_reference_kinds_and_errors() -> None:
    assert isinstance(make_reference({"kind": "sin", "amplitude": 1, "omega": 2}), Sinusoid)
    assert isinstance(make_reference({"kind": "t_sin", "amplitude": 1, "omega": 1}), TimeSine)
    step = make_reference({"kind": "smooth_step", "height": 1, "start": 0, "duration": 1})
    assert isinstance(step, SmoothStep)
    sines = make_reference({"kind": "sum_of_sines", "amplitudes": [1, 2], "omegas": [1, 3]})
    assert isinstance(sines, SumOfSines)
    with pytest.raises(ValueError, match=r"kind must be one of sin, t_sin, smooth_step"):
        make_reference({"kind": "square", "amplitude": 1})
    with pytest.raises(ValueError, match=r"unknown parameter 'amp' for reference 'sin'"):
        make_reference({"kind": "sin", "amp": 1, "omega": 1})
    with pytest.raises(ValueError, match=r"reference 't_sin' needs parameter 'omega'"):
        make_reference({"kind": "t_sin", "amplitude": 1})
    with pytest.raises(TypeError, match="mapping"):
        make_reference(["sin"])
    with pytest.raises(ValueError, match="omega must be finite"):
        Sinusoid(1.0, float("inf"))
    with pytest.raises(ValueError, match="same length"):
        SumOfSines([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="duration must be > 0"):
        SmoothStep(1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="order must be an integer >= 0"):
        Sinusoid(1.0, 1.0).derivatives(0.0, -1)
    with pytest.raises(ValueError, match="n must be >= 1"):
        Sinusoid(1.0, 1.0).flat(0.0, 0)
    with pytest.raises(ValueError, match="t must be finite"):
        Sinusoid(1.0, 1.0).derivatives(np.nan, 2)


@settings(max_examples=examples(30), deadline=None)
@given(radius=st.floats(0.1, 3.0), omega=frequency, phase=finite, cx=finite, cz=finite)
def test_circle_matches_finite_differences_and_geometry(radius, omega, phase, cx, cz) -> None:
    reference = Circle(radius, omega, phase, cx, cz)
    times = np.linspace(-2.0, 6.0, 17)
    assert_derivatives_match_finite_differences(reference, times)
    d = reference.derivatives(times, 2)  # (T, 2 axes, 3)
    assert d.shape == (17, 2, 3)
    np.testing.assert_allclose(np.hypot(d[:, 0, 0] - cx, d[:, 1, 0] - cz), radius, rtol=1e-12)
    np.testing.assert_allclose(np.hypot(d[:, 0, 1], d[:, 1, 1]), radius * omega, rtol=1e-12)
    np.testing.assert_allclose(np.hypot(d[:, 0, 2], d[:, 1, 2]), radius * omega**2, rtol=1e-12)
    np.testing.assert_allclose(d[:, 0, 0], cx + radius * np.cos(omega * times + phase), atol=1e-12)


@settings(max_examples=examples(30), deadline=None)
@given(ax=finite, az=finite, omega=frequency, cx=finite, cz=finite)
def test_figure_eight_matches_finite_differences(ax, az, omega, cx, cz) -> None:
    reference = FigureEight(ax, az, omega, cx, cz)
    times = np.linspace(-2.0, 6.0, 17)
    assert_derivatives_match_finite_differences(reference, times)
    d = reference.derivatives(times, 0)[..., 0]
    np.testing.assert_allclose(d[:, 0], cx + ax * np.sin(omega * times), atol=1e-12)
    np.testing.assert_allclose(d[:, 1], cz + az * np.sin(2 * omega * times), atol=1e-12)


@settings(max_examples=examples(30), deadline=None)
@given(terms=st.lists(st.tuples(finite, frequency), min_size=1, max_size=3))
def test_per_axis_time_sine_matches_finite_differences(terms) -> None:
    amplitudes, omegas = (list(column) for column in zip(*terms, strict=True))
    reference = PerAxisTimeSine(amplitudes, omegas)
    times = np.linspace(0.0, 8.0, 17)
    assert_derivatives_match_finite_differences(reference, times)
    d = reference.derivatives(times, 0)[..., 0]
    np.testing.assert_allclose(
        d,
        np.array(amplitudes) * times[:, None] * np.sin(np.array(omegas) * times[:, None]),
        atol=1e-12,
    )


def test_per_axis_flat_stacks_the_chains() -> None:
    reference = FigureEight(1.0, 0.5, 0.7)
    t = np.linspace(0.0, 5.0, 11)
    d = reference.derivatives(t, 3)
    z_ref, v_ref = reference.flat(t, (3, 2))
    assert z_ref.shape == (11, 5) and v_ref.shape == (11, 2)
    np.testing.assert_array_equal(z_ref, np.concatenate([d[:, 0, :3], d[:, 1, :2]], axis=-1))
    np.testing.assert_array_equal(v_ref, np.stack([d[:, 0, 3], d[:, 1, 2]], axis=-1))
    z0, v0 = reference.flat(1.0, 3)
    assert z0.shape == (6,) and v0.shape == (2,) and reference.num_outputs == 2
    assert TimeSine(1.0, 1.0).num_outputs == 1


def test_planar_kinds_and_errors() -> None:
    circle = make_reference({"kind": "circle", "radius": 1.0, "omega": 0.5})
    assert isinstance(circle, Circle)
    eight = make_reference({"kind": "figure_eight", "amplitude_x": 1, "amplitude_z": 1, "omega": 1})
    assert isinstance(eight, FigureEight)
    family = make_reference({"kind": "per_axis_t_sin", "amplitudes": [1, 2], "omegas": [1, 2]})
    assert isinstance(family, PerAxisTimeSine) and family.num_outputs == 2
    with pytest.raises(ValueError, match="same length"):
        PerAxisTimeSine([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match=r"n must give 2 orders"):
        circle.flat(0.0, (3, 3, 3))
    with pytest.raises(ValueError, match="scalar references"):
        PerAxisReference([circle])
    with pytest.raises(ValueError, match="amplitude must be finite"):
        Circle(float("nan"), 1.0)


TABULATED = [
    (TimeSine(0.2, 0.7), 3),
    (SumOfSines([0.1, -0.3], [0.5, 1.7], [0.2, 0.0], offset=0.4), 4),
    (SmoothStep(1.5, start=0.5, duration=2.0, smoothness=4), 4),
    (make_reference({"kind": "circle", "radius": 1.0, "omega": 0.5}), (3, 3)),
    (
        make_reference(
            {"kind": "figure_eight", "amplitude_x": 1.0, "amplitude_z": 0.5, "omega": 0.4}
        ),
        (3, 2),
    ),
]


@pytest.mark.parametrize(("reference", "orders"), TABULATED)
def test_tabulated_reference_equals_the_evaluation_at_each_time_alone(reference, orders) -> None:
    """Each grid row equals ``reference.flat`` at that time alone, bit for bit, as a fresh copy."""
    t = np.arange(400) * 0.01
    tabulated = TabulatedReference(reference, t, orders)
    for k in range(t.size):
        z, v = tabulated.flat(t[k], orders)
        z_alone, v_alone = reference.flat(t[k], orders)
        assert np.array_equal(z, z_alone) and np.array_equal(v, v_alone), k
    z, _ = tabulated.flat(t[3], orders)
    z[:] = np.nan  # a caller may write into what it gets
    assert np.array_equal(tabulated.flat(t[3], orders)[0], reference.flat(t[3], orders)[0])
    np.testing.assert_array_equal(tabulated.table[0], reference.flat(t, orders)[0])


def test_tabulated_reference_defers_every_other_query() -> None:
    """Off-grid times, other orders and arrays of times go to the reference; so do attributes."""
    reference = TimeSine(0.2, 0.7)
    tabulated = TabulatedReference(reference, np.arange(10) * 0.1, 3)
    for t, n in [(0.05, 3), (0.1, 2), (0.1, 4)]:
        for got, expected in zip(tabulated.flat(t, n), reference.flat(t, n), strict=True):
            assert np.array_equal(got, expected)
    times = np.array([0.0, 0.1, 0.25])
    assert np.array_equal(tabulated.flat(times, 3)[0], reference.flat(times, 3)[0])
    assert tabulated.amplitude == 0.2 and tabulated.num_outputs == 1
    assert np.array_equal(tabulated.derivatives(0.3, 5), reference.derivatives(0.3, 5))
