"""Multi-input plants (p flat outputs, m inputs): maps round-trip, autograd Lie derivatives,
psi = (y_i^(n_i)) along simulated trajectories, the inverse realising a prescribed flat input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from flatgp_torch._array import SCALAR_MATH
from flatgp_torch.systems import SYSTEMS, FlatSystem, PlanarQuadrotor, make_system
from flatgp_torch.systems.integration import integrate_hold
from tests.helpers.budget import examples

NAMES = sorted(n for n, c in SYSTEMS.items() if c.num_outputs > 1 or c.num_inputs > 1)
# Open-loop excitation u(t) (m,) and initial state, inside the flat maps' domain.
EXCITATION = {
    "planar_quadrotor": (
        lambda t: np.stack([0.5 * np.sin(2.0 * t), 0.1 * np.sin(3.0 * t) + 0.05], axis=-1),
        [0.0, 0.2, 0.1, -0.1, 0.1, 9.81],
    ),
    "two_link_arm": (
        lambda t: np.stack([5.0 + np.sin(2.0 * t), 1.0 + 0.5 * np.cos(3.0 * t)], axis=-1),
        [0.3, 0.0, -0.2, 0.1],
    ),
}


def random_states(system: FlatSystem, rng: np.random.Generator, size: int = 64) -> np.ndarray:
    x = rng.uniform(-1.0, 1.0, size=(size, system.state_dim))
    if isinstance(system, PlanarQuadrotor):
        x[:, 4] *= 2.5  # pitch beyond pi/2: the half-angle atan2 of flat_to_state
        x[:, 5] = rng.uniform(3.0, 20.0, size)  # thrust > 0
    return x


@pytest.fixture(params=[(name, variant) for name in NAMES for variant in ("true", "nominal")])
def system(request: pytest.FixtureRequest) -> FlatSystem:
    name, variant = request.param
    return make_system(name, variant=variant)


def test_registry_orders_and_inputs() -> None:
    assert NAMES == ["planar_quadrotor", "two_link_arm"]
    for name in NAMES:
        cls = SYSTEMS[name]
        assert cls.num_outputs == 2 and cls.num_inputs == 2
    assert SYSTEMS["planar_quadrotor"].flat_order == 6
    assert make_system("planar_quadrotor").output_indices == (0, 3)
    assert make_system("two_link_arm").output_indices == (0, 2)


def test_maps_round_trip(system: FlatSystem, rng: np.random.Generator) -> None:
    x = random_states(system, rng)
    z = system.state_to_flat(x)
    assert z.shape == (64, system.flat_order)
    np.testing.assert_allclose(system.flat_to_state(z), x, atol=1e-12)
    np.testing.assert_allclose(system.state_to_flat(system.flat_to_state(z)), z, atol=1e-11)
    u = rng.normal(size=(64, system.num_inputs))
    v = system.flat_input(z, u)
    assert v.shape == (64, system.num_outputs)
    np.testing.assert_allclose(system.inverse(z, v), u, atol=1e-9)
    np.testing.assert_array_equal(system.output(x), z[:, list(system.output_indices)])
    assert system.alpha(z).shape == (64, 2) and system.beta(z).shape == (64, 2, 2)


def test_planar_quadrotor_decoupling_determinant(rng: np.random.Generator) -> None:
    """det beta = -k T / tau with T read from the state, not from the flat maps."""
    for variant in ("true", "nominal"):
        plant = make_system("planar_quadrotor", variant=variant)
        x = random_states(plant, rng)
        beta = plant.beta(plant.state_to_flat(x))
        expected = -plant.params.thrust_gain * x[:, 5] / plant.params.tau
        np.testing.assert_allclose(np.linalg.det(beta), expected, rtol=1e-12)


def test_two_link_arm_beta_is_symmetric_positive_definite(rng: np.random.Generator) -> None:
    """beta = M(q)^{-1} of an inertia matrix: symmetric positive definite at every state."""
    plant = make_system("two_link_arm")
    beta = plant.beta(plant.state_to_flat(random_states(plant, rng)))
    np.testing.assert_array_equal(beta, np.swapaxes(beta, -1, -2))
    assert np.all(np.linalg.eigvalsh(beta) > 0)


@pytest.mark.parametrize("name", NAMES)
def test_alpha_beta_are_lie_derivatives(name: str, rng: np.random.Generator) -> None:
    r"""By autograd of state_to_flat and the vector field: along each output's chain
    grad z_k . f(x, u) = z_{k+1} for every u, and at the chain's end
    grad z_k . f(x, u) = alpha_i + beta_i u, read off at u = 0 and u = e_j."""
    torch = pytest.importorskip("torch")
    for variant in ("true", "nominal"):
        plant = make_system(name, variant=variant)
        x_np = random_states(plant, rng, size=32)
        x = torch.tensor(x_np, dtype=torch.float64, requires_grad=True)
        z = plant.state_to_flat(x)
        m = plant.num_inputs
        inputs = [np.zeros(m), *np.eye(m), rng.normal(size=m)]
        fields = [plant.dynamics(x, torch.tensor(u)).detach() for u in inputs]
        z_np = plant.state_to_flat(x_np)
        alpha, beta = plant.alpha(z_np), plant.beta(z_np)
        ends = {
            start + order - 1: i
            for i, (start, order) in enumerate(
                zip(plant.output_indices, plant.flat_orders, strict=True)
            )
        }
        for k in range(plant.flat_order):
            (gradient,) = torch.autograd.grad(z[:, k].sum(), x, retain_graph=True)
            lie = [(gradient * f).sum(-1).numpy() for f in fields]
            if k not in ends:
                for value in lie:
                    np.testing.assert_allclose(value, z_np[:, k + 1], rtol=1e-10, atol=1e-10)
                continue
            i = ends[k]
            np.testing.assert_allclose(alpha[:, i], lie[0], rtol=1e-10, atol=1e-9)
            for j in range(m):
                np.testing.assert_allclose(beta[:, i, j], lie[1 + j] - lie[0], rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(
                alpha[:, i] + beta[:, i] @ inputs[-1], lie[-1], rtol=1e-10, atol=1e-9
            )


def _solve(plant: FlatSystem, control, x0, t_end: float = 2.0):
    return solve_ivp(
        lambda t, x: plant.dynamics(x, control(t, x)),
        (0.0, t_end),
        x0,
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
        dense_output=True,
    )


@pytest.mark.parametrize("name", NAMES)
def test_flat_input_is_derivative_of_flat_state_along_trajectory(name: str) -> None:
    """Finite differences of the simulated flat state: dz/dt shifts each chain and ends in v_i."""
    plant = make_system(name)
    u_of_t, x0 = EXCITATION[name]
    solution = _solve(plant, lambda t, x: u_of_t(t), x0)
    times, step = np.linspace(0.1, 1.9, 19), 1e-3

    def flat_at(offset: float) -> np.ndarray:
        return plant.state_to_flat(solution.sol(times + offset * step).T)

    z = flat_at(0.0)
    dz_dt = (flat_at(-2) - 8 * flat_at(-1) + 8 * flat_at(1) - flat_at(2)) / (12 * step)
    v = plant.flat_input(z, u_of_t(times))
    expected = np.empty_like(z)
    for i, (start, order) in enumerate(zip(plant.output_indices, plant.flat_orders, strict=True)):
        expected[:, start : start + order - 1] = z[:, start + 1 : start + order]
        expected[:, start + order - 1] = v[:, i]
    scale = np.abs(expected).max()
    np.testing.assert_allclose(dz_dt, expected, atol=1e-5 * scale, rtol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_inverse_realises_a_prescribed_flat_input(name: str) -> None:
    r"""Under u = inverse(z(x), v(t)) with v_i(t) = a_i sin(w_i t), y_i^(n_i) = v_i, so each
    chain is a polynomial plus a sine in closed form (as for the single-input plants)."""
    plant = make_system(name)
    _, x0 = EXCITATION[name]
    amplitudes, omegas = np.array([0.5, -0.3]), np.array([1.5, 2.0])
    z0 = plant.state_to_flat(np.asarray(x0))
    solution = _solve(
        plant,
        lambda t, x: plant.inverse(plant.state_to_flat(x), amplitudes * np.sin(omegas * t)),
        x0,
    )
    times = np.linspace(0.0, 2.0, 21)
    z = plant.state_to_flat(solution.sol(times).T)
    for i, (start, n) in enumerate(zip(plant.output_indices, plant.flat_orders, strict=True)):
        a, w = amplitudes[i], omegas[i]
        coefficients = [
            (z0[start + k] - a * w ** (k - n) * np.sin((k - n) * np.pi / 2)) / math.factorial(k)
            for k in range(n)
        ]
        for k in range(n):
            expected = sum(
                coefficients[j] * math.perm(j, k) * times ** (j - k) for j in range(k, n)
            ) + a * w ** (k - n) * np.sin(w * times + (k - n) * np.pi / 2)
            np.testing.assert_allclose(
                z[:, start + k], expected, atol=1e-8 * (1 + np.abs(expected).max())
            )


def test_maps_of_one_state_are_bit_identical_to_rows_of_a_batch(
    system: FlatSystem, rng: np.random.Generator
) -> None:
    x = random_states(system, rng, size=8)
    z = system.state_to_flat(x)
    u = rng.normal(size=(8, system.num_inputs))
    for method, states in (
        (system.output, x),
        (system.state_to_flat, x),
        (system.flat_to_state, z),
        (system.alpha, z),
        (system.beta, z),
    ):
        rows = method(states)
        for i in range(8):
            np.testing.assert_array_equal(method(states[i]), rows[i])
    alpha, beta = system.alpha(z), system.beta(z)
    v, inverse = system.flat_input(z, u), system.inverse(z, u)
    for i in range(8):
        alpha_i, beta_i = system.alpha_beta_of_floats(z[i].tolist())
        np.testing.assert_array_equal(alpha_i, alpha[i])
        np.testing.assert_array_equal(beta_i, beta[i])
        np.testing.assert_allclose(system.flat_input(z[i], u[i]), v[i], rtol=1e-14)
        np.testing.assert_allclose(system.inverse(z[i], u[i]), inverse[i], rtol=1e-12)
        components = system.vector_field(SCALAR_MATH, x[i].tolist(), u[i].tolist())
        assert all(type(value) is float for value in components)
        np.testing.assert_array_equal(components, system.dynamics(x, u)[i])


def test_torch_tensors_match_numpy_and_are_differentiable(
    system: FlatSystem, rng: np.random.Generator
) -> None:
    torch = pytest.importorskip("torch")
    z_np = system.state_to_flat(random_states(system, rng, size=6))
    u_np = rng.normal(size=(6, system.num_inputs))
    z = torch.tensor(z_np, requires_grad=True)
    for method in (system.alpha, system.beta, system.flat_to_state):
        result = method(z)
        assert isinstance(result, torch.Tensor) and result.dtype == torch.float64
        np.testing.assert_allclose(result.detach().numpy(), method(z_np), rtol=1e-12, atol=1e-14)
    assert torch.autograd.gradcheck(lambda q: system.flat_input(q, torch.tensor(u_np)), (z,))
    assert torch.autograd.gradcheck(lambda q: system.inverse(q, torch.tensor(u_np)), (z,))


@pytest.mark.parametrize("name", NAMES)
def test_integrate_hold_single_and_batched_agree_with_an_ode_solver(name: str) -> None:
    """The simulator's RK4 under a held (m,) input: a rollout on floats is bit-identical to its
    row of a batch, and both agree with DOP853 at tight tolerances."""
    plant = make_system(name)
    u_of_t, x0 = EXCITATION[name]
    x = np.array([x0, x0])
    x[1, 1] += 0.05
    u = u_of_t(np.array([0.3, 0.7]))
    batched = integrate_hold(plant, x, u, 1e-3, 100)
    single = integrate_hold(plant, x[:1], u[:1], 1e-3, 100)
    np.testing.assert_array_equal(single[0], batched[0])
    for row in range(2):
        solution = solve_ivp(
            lambda t, s, r=row: plant.dynamics(s, u[r]),
            (0.0, 0.1),
            x[row],
            method="DOP853",
            rtol=1e-12,
            atol=1e-12,
        )
        np.testing.assert_allclose(batched[row], solution.y[:, -1], atol=1e-9)


def test_shape_errors() -> None:
    plant = make_system("planar_quadrotor")
    with pytest.raises(ValueError, match=r"u must have shape \(\.\.\., 2\)"):
        plant.dynamics(np.zeros(6), 0.0)
    with pytest.raises(ValueError, match=r"v must have shape \(\.\.\., 2\)"):
        plant.inverse(np.zeros(6), np.zeros(3))
    with pytest.raises(ValueError, match=r"u must have shape \(\.\.\., 2\)"):
        plant.flat_input(np.zeros(6), 1.0)
    with pytest.raises(ValueError, match=r"'thrust_gain' must be > 0"):
        make_system("planar_quadrotor", {"thrust_gain": 0.0})


coordinate = st.floats(-5.0, 5.0, allow_nan=False)


@settings(max_examples=examples(50), deadline=None)
@given(
    position=st.tuples(coordinate, coordinate, coordinate, coordinate),
    pitch=st.floats(-3.0, 3.0),
    thrust=st.floats(0.5, 40.0),
    inputs=st.tuples(coordinate, coordinate),
)
def test_planar_quadrotor_maps_invert_each_other(position, pitch, thrust, inputs) -> None:
    """Any state with T > 0 and |theta| < pi: x -> z -> x, and u -> v -> u through the
    decoupling matrix, for the true and the nominal parameters."""
    x = np.array([*position, pitch, thrust])
    u = np.array(inputs)
    for variant in ("true", "nominal"):
        plant = make_system("planar_quadrotor", variant=variant)
        z = plant.state_to_flat(x)
        np.testing.assert_allclose(plant.flat_to_state(z), x, rtol=1e-12, atol=1e-11)
        np.testing.assert_allclose(plant.inverse(z, plant.flat_input(z, u)), u, atol=1e-8)
