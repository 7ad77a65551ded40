"""Flat systems: maps round-trip, psi = y^(n) along simulated trajectories, Lie derivatives."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from flatgp_torch._array import SCALAR_MATH, SHARED_FUNCTIONS
from flatgp_torch.systems import SYSTEMS, FlatSystem, Quadrotor1D, make_system
from flatgp_torch.systems.base import flat_map

# The single-output, single-input plants; tests/systems/test_multi_input.py covers the others.
NAMES = sorted(n for n, c in SYSTEMS.items() if c.num_outputs == 1 and c.num_inputs == 1)
# Open-loop excitation and initial state for each system, kept inside the flat maps' domain.
EXCITATION = {
    "quadrotor_1d": (lambda t: 0.3 * np.sin(2.0 * t) + 0.1, [0.0, 0.2, 0.1]),
    "pendulum": (lambda t: 0.8 * np.sin(3.0 * t), [0.3, -0.5]),
    "flexible_joint": (lambda t: 0.3 * np.sin(2.0 * t), [0.2, 0.0, 0.25, 0.1]),
}


def random_states(system: FlatSystem, rng: np.random.Generator, size: int = 64) -> np.ndarray:
    x = rng.uniform(-1.0, 1.0, size=(size, system.state_dim))
    if isinstance(system, Quadrotor1D):
        x[:, 2] *= 1.2  # pitch inside the domain |theta| < PITCH_LIMIT
    return x


@pytest.fixture(params=[(name, variant) for name in NAMES for variant in ("true", "nominal")])
def system(request: pytest.FixtureRequest) -> FlatSystem:
    name, variant = request.param
    return make_system(name, variant=variant)


def test_every_system_names_the_unit_of_each_input() -> None:
    for cls in SYSTEMS.values():
        assert len(cls.input_units) == cls.num_inputs, cls.name
    assert Quadrotor1D.input_units == ("rad",)

    class Unitless(Quadrotor1D):
        input_units = ()

    assert Unitless.input_units == ()
    with pytest.raises(TypeError, match="input_units: 2 units for 1 inputs"):

        class Wrong(Quadrotor1D):
            input_units = ("rad", "rad")


def test_registry_and_paper_parameters() -> None:
    orders = {name: cls.flat_orders for name, cls in SYSTEMS.items()}
    assert orders == {
        "quadrotor_1d": (3,),
        "pendulum": (2,),
        "flexible_joint": (4,),
        "planar_quadrotor": (3, 3),
        "two_link_arm": (2, 2),
    }
    assert all(cls.flat_order == sum(cls.flat_orders) for cls in SYSTEMS.values())
    true, nominal = make_system("quadrotor_1d"), make_system("quadrotor_1d", variant="nominal")
    assert (true.params.tau, true.params.thrust, true.params.drag) == (0.2, 10.0, 0.3)
    assert (nominal.params.tau, nominal.params.thrust, nominal.params.drag) == (0.15, 7.0, 0.0)
    assert true.input_bounds is None
    for name in SYSTEMS:
        assert make_system(name).params != make_system(name, variant="nominal").params


def test_maps_round_trip(system: FlatSystem, rng: np.random.Generator) -> None:
    x = random_states(system, rng)
    z = system.state_to_flat(x)
    assert z.shape == (64, system.flat_order) and z.dtype == np.float64
    np.testing.assert_allclose(system.flat_to_state(z), x, atol=1e-12)
    np.testing.assert_allclose(system.state_to_flat(system.flat_to_state(z)), z, atol=1e-12)
    u = rng.normal(size=64)
    np.testing.assert_allclose(system.inverse(z, system.flat_input(z, u)), u, atol=1e-9)
    assert system.output(x).shape == (64,)
    np.testing.assert_array_equal(system.output(x), z[:, 0])


def test_maps_vectorise_over_leading_dims(system: FlatSystem, rng: np.random.Generator) -> None:
    x = random_states(system, rng, size=12).reshape(3, 4, system.state_dim)
    z = system.state_to_flat(x)
    assert z.shape == (3, 4, system.flat_order)
    assert system.alpha(z).shape == system.beta(z).shape == (3, 4)
    assert system.dynamics(x, 0.5).shape == x.shape
    np.testing.assert_allclose(system.alpha(z)[1, 2], system.alpha(z[1, 2]))
    np.testing.assert_allclose(system.dynamics(x[0, 0], 0.5), system.dynamics(x, 0.5)[0, 0])


@pytest.mark.parametrize("name", NAMES)
def test_flat_input_is_nth_derivative_of_output_along_trajectory(name: str) -> None:
    """z_{i+1} = dz_i/dt and v = psi(z, u) = d z_n / dt by central differences, so that
    z = [y, ..., y^(n-1)] and psi = y^(n) along a trajectory of the true dynamics."""
    plant = make_system(name)
    u_of_t, x0 = EXCITATION[name]
    solution = solve_ivp(
        lambda t, x: plant.dynamics(x, u_of_t(t)),
        (0.0, 2.0),
        x0,
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
        dense_output=True,
    )
    times, step = np.linspace(0.1, 1.9, 19), 1e-3

    def flat_at(offset: float) -> np.ndarray:
        return plant.state_to_flat(solution.sol(times + offset * step).T)

    z = flat_at(0.0)
    # fourth-order central difference: error O(step^4)
    dz_dt = (flat_at(-2) - 8 * flat_at(-1) + 8 * flat_at(1) - flat_at(2)) / (12 * step)
    v = plant.flat_input(z, u_of_t(times))
    expected = np.concatenate([z[:, 1:], v[:, None]], axis=1)
    scale = np.abs(expected).max(axis=0)
    np.testing.assert_allclose(dz_dt, expected, atol=1e-5 * scale.max(), rtol=1e-5)


@pytest.mark.parametrize("name", NAMES)
def test_inverse_realises_a_prescribed_flat_input(name: str) -> None:
    r"""Integrate the plant under the continuous feedback u = inverse(z(x), v(t)) with
    v(t) = a sin(w t): then y^(n) = v exactly, so y is known in closed form,

    .. math:: y(t) = \sum_{i<n} c_i t^i + a w^{-n} \sin(w t - n\pi/2), \qquad
        c_i = \big(z_{0,i} - a w^{i-n} \sin((i - n)\pi/2)\big) / i!,

    and so are z = [y, ..., y^(n-1)]. This checks dynamics, state_to_flat, alpha, beta and
    inverse together against calculus, not against each other."""
    plant = make_system(name)
    n, (_, x0), (a, w) = plant.flat_order, EXCITATION[name], (0.5, 1.5)
    z0 = plant.state_to_flat(np.asarray(x0))
    solution = solve_ivp(
        lambda t, x: plant.dynamics(x, plant.inverse(plant.state_to_flat(x), a * np.sin(w * t))),
        (0.0, 2.0),
        x0,
        method="DOP853",
        rtol=1e-12,
        atol=1e-12,
        dense_output=True,
    )
    times = np.linspace(0.0, 2.0, 21)
    coefficients = [
        (z0[i] - a * w ** (i - n) * np.sin((i - n) * np.pi / 2)) / math.factorial(i)
        for i in range(n)
    ]
    expected = np.stack(
        [
            sum(coefficients[i] * math.perm(i, k) * times ** (i - k) for i in range(k, n))
            + a * w ** (k - n) * np.sin(w * times + (k - n) * np.pi / 2)
            for k in range(n)
        ],
        axis=-1,
    )
    z = plant.state_to_flat(solution.sol(times).T)
    np.testing.assert_allclose(z, expected, atol=1e-8 * (1.0 + np.abs(expected).max()))


@pytest.mark.parametrize("name", NAMES)
def test_vector_field_on_floats_is_bit_identical_to_dynamics(
    name: str, rng: np.random.Generator
) -> None:
    """The simulator's unbatched fast path (Python floats) against rows of the array path."""
    plant = make_system(name)
    x, u = random_states(plant, rng, size=16), rng.normal(size=16)
    rows = plant.dynamics(x, u)
    for i in range(16):
        components = plant.vector_field(SCALAR_MATH, x[i].tolist(), float(u[i]))
        assert all(type(value) is float for value in components)
        np.testing.assert_array_equal(components, rows[i])


def single_state_cases(system: FlatSystem, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """States x, flat states z (inside and, for the quadrotor, outside the pitch domain, and
    one NaN row) and inputs u, 16 rows each."""
    x = random_states(system, rng, size=16)
    z = system.state_to_flat(random_states(system, rng, size=16))
    z[0, -1], z[1, -1], z[2, 0] = 50.0, -50.0, np.nan
    return x, z, rng.normal(size=16)


def test_maps_of_one_state_are_bit_identical_to_rows_of_a_batch(
    system: FlatSystem, rng: np.random.Generator
) -> None:
    """One state of shape (n,) or (1, n) takes the float path: same bits as its batch row,
    and the shape the array path gives (a 0-d float64 for (n,), (1,) or (1, k) for (1, n))."""
    x, z, u = single_state_cases(system, rng)
    for method, states in (
        (system.output, x),
        (system.state_to_flat, x),
        (system.flat_to_state, z),
        (system.alpha, z),
        (system.beta, z),
    ):
        rows = method(states)
        for i in range(16):
            single, one_row = method(states[i]), method(states[i : i + 1])
            assert np.shape(single) == rows.shape[1:] and np.shape(one_row) == rows[i : i + 1].shape
            assert single.dtype == one_row.dtype == np.float64
            np.testing.assert_array_equal(single, rows[i])
            np.testing.assert_array_equal(one_row, rows[i : i + 1])
    alpha_rows, beta_rows = system.alpha(z), system.beta(z)
    for i in range(16):
        alpha_i, beta_i = system.alpha_beta_of_floats(z[i].tolist())
        assert type(alpha_i) is float and type(beta_i) is float
        np.testing.assert_array_equal([alpha_i, beta_i], [alpha_rows[i], beta_rows[i]])
    for method in (system.flat_input, system.inverse):
        rows = method(z, u)
        for i in range(16):
            np.testing.assert_array_equal(method(z[i], float(u[i])), rows[i])
            for z_i, u_i in (
                (z[i], u[i : i + 1]),
                (z[i : i + 1], u[i]),
                (z[i : i + 1], u[i : i + 1]),
            ):
                result = method(z_i, u_i)
                assert result.shape == (1,) and result.dtype == np.float64
                np.testing.assert_array_equal(result, rows[i : i + 1])
            assert np.shape(method(z[i], u[i])) == ()


def test_maps_of_one_state_never_use_the_array_path(
    system: FlatSystem, rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The per-step calls (one state, one input) stay on floats: with the array dispatch
    disabled they still work, while a batch of two states needs it."""
    import flatgp_torch.systems.base as base

    def no_arrays(*values: object) -> None:
        raise AssertionError("array path taken")

    x, z, u = single_state_cases(system, rng)
    monkeypatch.setattr(base, "as_arrays", no_arrays)
    system.output(x[3]), system.state_to_flat(x[3][None]), system.flat_to_state(z[3])
    system.alpha(z[3][None]), system.beta(z[3])
    system.flat_input(z[3][None], u[3:4]), system.inverse(z[3], 0.5)
    system.alpha_beta_of_floats(z[3].tolist())
    with pytest.raises(AssertionError, match="array path taken"):
        system.alpha(z[:2])


def test_alpha_beta_of_floats_without_flat_map_formulas(rng: np.random.Generator) -> None:
    """A subclass may write alpha and beta without flat_map: the float path then calls them."""

    class PlainMaps(Quadrotor1D):
        def alpha(self, z):
            return -2.0 * np.asarray(z)[..., 0]

        def beta(self, z):
            return 1.0 + np.asarray(z)[..., 1] ** 2

    z = rng.normal(size=3)
    assert PlainMaps().alpha_beta_of_floats(z.tolist()) == (-2.0 * z[0], 1.0 + z[1] ** 2)


def test_scalar_math_is_numpy_on_floats(rng: np.random.Generator) -> None:
    """Same bits as numpy's array ufuncs (not math's: arcsin differs on AVX-512); torch has
    every name too, so a vector field written against them runs on all three."""
    torch = pytest.importorskip("torch")
    values = rng.uniform(0.05, 0.95, 200)
    for name in SHARED_FUNCTIONS:
        on_floats = [getattr(SCALAR_MATH, name)(float(value)) for value in values]
        assert all(type(value) is float for value in on_floats)
        np.testing.assert_array_equal(on_floats, getattr(np, name)(values))
        assert callable(getattr(torch, name))


@pytest.mark.parametrize("name", NAMES)
def test_alpha_beta_are_lie_derivatives(name: str, rng: np.random.Generator) -> None:
    r"""With the control-affine split f(x, u) = f0(x) + g(x) u, by autograd:
    grad z_i . f = z_{i+1} (i < n), alpha = grad z_n . f0 and beta = grad z_n . g."""
    torch = pytest.importorskip("torch")
    for variant in ("true", "nominal"):
        plant = make_system(name, variant=variant)
        x_np = random_states(plant, rng, size=32)
        x = torch.tensor(x_np, dtype=torch.float64, requires_grad=True)
        z = plant.state_to_flat(x)
        drift = plant.dynamics(x, 0.0).detach()
        control = (plant.dynamics(x, 1.0) - plant.dynamics(x, 0.0)).detach()
        n = plant.flat_order
        lie = []
        for i in range(n):
            (gradient,) = torch.autograd.grad(z[:, i].sum(), x, retain_graph=True)
            lie.append(((gradient * drift).sum(-1), (gradient * control).sum(-1)))
        z_np = plant.state_to_flat(x_np)
        for i in range(n - 1):
            np.testing.assert_allclose(lie[i][0].numpy(), z_np[:, i + 1], atol=1e-10)
            np.testing.assert_allclose(lie[i][1].numpy(), 0.0, atol=1e-10)
        np.testing.assert_allclose(plant.alpha(z_np), lie[-1][0].numpy(), rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(plant.beta(z_np), lie[-1][1].numpy(), rtol=1e-10)


@pytest.mark.parametrize("name", NAMES)
def test_torch_tensors_match_numpy_and_are_differentiable(
    name: str, rng: np.random.Generator
) -> None:
    torch = pytest.importorskip("torch")
    plant = make_system(name, variant="nominal")
    z_np = plant.state_to_flat(random_states(plant, rng, size=8))
    u_np = rng.normal(size=8)
    z = torch.tensor(z_np, requires_grad=True)
    for method in (plant.alpha, plant.beta, plant.flat_to_state):
        result = method(z)
        assert isinstance(result, torch.Tensor) and result.dtype == torch.float64
        np.testing.assert_allclose(result.detach().numpy(), method(z_np), rtol=1e-12, atol=1e-14)
    v = plant.flat_input(z, u_np)  # a numpy u is promoted to the tensor's dtype
    np.testing.assert_allclose(v.detach().numpy(), plant.flat_input(z_np, u_np), rtol=1e-12)
    assert plant.alpha(z.float()).dtype == torch.float32
    assert torch.autograd.gradcheck(lambda q: plant.flat_input(q, torch.tensor(u_np)), (z,))
    assert torch.autograd.gradcheck(lambda q: plant.inverse(q, torch.tensor(u_np)), (z,))


def test_quadrotor_clips_pitch_outside_domain() -> None:
    plant = make_system("quadrotor_1d", variant="nominal")  # thrust 7
    z = np.array([[0.0, 0.0, 9.0], [0.0, 0.0, -50.0]])
    pitch = plant.flat_to_state(z)[:, 2]
    np.testing.assert_allclose(pitch, [Quadrotor1D.PITCH_LIMIT, -Quadrotor1D.PITCH_LIMIT])
    assert np.all(plant.beta(z) > 0) and np.all(np.isfinite(plant.alpha(z)))
    assert np.all(np.isfinite(plant.inverse(z, np.zeros(2))))


def test_make_system_errors() -> None:
    with pytest.raises(ValueError, match=r"unknown system 'rocket'.*quadrotor_1d"):
        make_system("rocket")
    with pytest.raises(ValueError, match=r"unknown parameter 'Thrust'.*valid: tau, thrust, drag"):
        make_system("quadrotor_1d", {"Thrust": 3.0})
    with pytest.raises(ValueError, match="variant"):
        make_system("pendulum", variant="estimated")
    with pytest.raises(ValueError, match=r"'tau' must be > 0"):
        make_system("quadrotor_1d", {"tau": -0.1})
    with pytest.raises(ValueError, match=r"'damping' must be >= 0"):
        make_system("pendulum", {"damping": -1.0})
    with pytest.raises(ValueError, match=r"'stiffness' must be finite"):
        make_system("flexible_joint", {"stiffness": float("nan")})
    with pytest.raises(TypeError, match=r"'mass' must be a real number"):
        make_system("pendulum", {"mass": "heavy"})
    with pytest.raises(ValueError, match="input_bounds"):
        make_system("pendulum", input_bounds=(2.0, -2.0))
    with pytest.raises(ValueError, match=r"z must have shape \(\.\.\., 3\)"):
        make_system("quadrotor_1d").alpha(np.zeros(4))
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., 4\)"):
        make_system("flexible_joint").dynamics(np.zeros(3), 0.0)
    with pytest.raises(ValueError, match=r"z must have shape \(\.\.\., 2\)"):
        make_system("pendulum").inverse(np.zeros((1, 3)), 0.0)
    with pytest.raises(ValueError, match=r"argument must be 'x' or 'z', got 'y'"):
        flat_map("y")


def test_overrides_and_spec_round_trip() -> None:
    plant = make_system("pendulum", {"mass": 2.0}, variant="nominal", input_bounds=(-3, 3))
    assert plant.params.mass == 2.0 and plant.params.damping == 0.0
    assert plant.input_bounds == (-3.0, 3.0)
    spec = plant.to_spec()
    rebuilt = make_system(spec["system"], spec["params"])
    assert rebuilt.params == plant.params and type(rebuilt) is type(plant)


def test_numpy_path_never_imports_torch() -> None:
    code = (
        "import sys, numpy as np\n"
        "from flatgp_torch.systems import make_system\n"
        "import flatgp_torch.simulation, flatgp_torch.sensors, flatgp_torch.references\n"
        "for name in ('quadrotor_1d', 'pendulum', 'flexible_joint'):\n"
        "    s = make_system(name)\n"
        "    z = np.zeros((2, s.flat_order))\n"
        "    s.inverse(z, s.flat_input(z, 0.1)); s.dynamics(s.flat_to_state(z), 0.1)\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
