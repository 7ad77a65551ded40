r"""Fixed-step closed-loop simulation of a flat plant under a sampled-data controller.

The TRUE plant :math:`\dot x = f(x, u)` is integrated with classical RK4 at ``sim_dt``; the
controller runs at ``control_dt`` (an integer multiple) and its input is held constant in
between (zero-order hold), after saturation to the input bounds. At each control instant
:math:`t_k = k\,\Delta t`:

1. measure :math:`y_k = h(s_k) + \varepsilon_k` with :math:`s_k = [z(t_k), \psi(z(t_k),
   u_{k-1})]` (the flat input under the input held just before :math:`t_k`, :math:`u_{-1} =
   0`); a dropped sample is NaN and is passed to the estimator as such;
2. ``estimator.update(y_k)``; the controller sees :math:`\hat z_k` = ``estimator.z``
   (the true :math:`z(t_k)` when there is no estimator);
3. :math:`u_k^{cmd}` = ``controller.compute(t_k, z_hat, reference)``, applied as
   :math:`u_k = \operatorname{clip}(u_k^{cmd}, u_{min}, u_{max})` over :math:`[t_k, t_{k+1})`;
4. ``estimator.predict(v_input)``, with :math:`v_{input} = \hat\psi(\hat z_k, u_k)` of
   ``process_model`` when one is given (else ``None``).

Row :math:`k` of a :class:`Rollout` holds the quantities at :math:`t_k`; the flat input
:math:`v_k = \psi(z(t_k), u_k)` is the one right after the new input is applied.

A :class:`~flatgp_torch.estimation.FlatStateEKF` is not stepped through its own ``update`` and
``predict`` (filterpy) but as a row of a :class:`~flatgp_torch.batch_estimation.BatchFlatStateEKF`
with every filter of the batch of one flat order and sensor model -- a batch of one in
:func:`simulate` -- whose numbers do not depend on the other rows (the same equations; it agrees
with filterpy to rounding); after the run the filter holds its final state. The sensor's
noise-free :math:`h` is evaluated for the whole batch, the noise drawn from each rollout's own
generator (:meth:`~flatgp_torch.sensors.Sensor.measure_each`).

The estimator is reset before the first step to :math:`s_0 = [z(0), \hat\psi(z(0), u_{-1} =
0)]`: the true initial flat state (a known initial condition) and the flat input that
``process_model`` predicts there; without ``process_model`` the estimator has no model, and
:math:`v_0` is the true plant's :math:`\psi(z(0), 0)`.

When the controller has a ``clf`` (a :class:`~flatgp_torch.control.clf.ClfDesign`), the CLF
decrease condition (7) of the paper is evaluated on the true plant at every :math:`t_k` by
:meth:`~flatgp_torch.control.clf.ClfDesign.decrease_holds`:

.. math::

    2 e^\top P \dot e \le -c_3\, e^\top P e, \qquad e = z - z_{ref}, \qquad
    \dot e = [z_2, \dots, z_n, \psi(z, u_k)] - [z_{ref,2}, \dots, z_{ref,n}, v_{ref}],

with absolute and relative tolerances ``CLF_TOLERANCE``.

**Several inputs and flat outputs.** For a plant with ``m > 1`` inputs and ``p`` flat outputs of
orders :math:`(n_1, \dots, n_p)` the same loop runs on vectors: :math:`u_k \in \mathbb R^m` is
clipped channel by channel to its bounds (``input_bounds``: one ``(u_min, u_max)`` pair or
``None`` per channel), :math:`v_k \in \mathbb R^p`, the reference is evaluated with the
orders, the estimator's state is :math:`s = [z, v]` of length :math:`n + p`, and condition (7)
uses the block-diagonal chains, :math:`\dot e = A e + B (\psi(z, u_k) - v_{ref})`
(:func:`~flatgp_torch.control.clf.integrator_chain`). The arrays of a :class:`Rollout` gain a
trailing axis of length ``m`` (inputs) or ``p`` (flat inputs); for ``m = p = 1`` every shape is
the scalar one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatgp_torch.batch_estimation import BatchFlatStateEKF
from flatgp_torch.estimation import FlatStateEKF
from flatgp_torch.references import Reference, TabulatedReference
from flatgp_torch.sensors import Sensor
from flatgp_torch.systems import FlatSystem
from flatgp_torch.systems.base import InputBounds, check_input_bounds
from flatgp_torch.systems.integration import integrate_hold, rk4_step

FloatArray = NDArray[np.float64]

__all__ = ["CLF_TOLERANCE", "Estimator", "Rollout", "rk4_step", "simulate", "simulate_batch"]

CLF_TOLERANCE = 1e-9
r"""``tol`` and ``rtol`` of the CLF check: holds if :math:`\dot V \le -c_3 V + 10^{-9}
(1 + |\dot V| + c_3 V)` (see :meth:`~flatgp_torch.control.clf.ClfDesign.decrease_holds`)."""


class Estimator(Protocol):
    """What :func:`simulate` needs from a flat-state estimator (e.g. ``FlatStateEKF``)."""

    @property
    def z(self) -> FloatArray: ...

    @property
    def v(self) -> float | FloatArray: ...

    def reset(self, s0: ArrayLike) -> None: ...

    def update(self, y: ArrayLike) -> bool: ...

    def predict(self, v_input: float | FloatArray | None = None) -> None: ...


@dataclass(frozen=True, eq=False)
class Rollout:
    """One closed-loop run; row ``k`` is control instant ``t[k]`` (``T`` rows).

    With ``m > 1`` inputs, ``u``, ``u_commanded`` and ``saturated`` are ``(T, m)``; with ``p > 1``
    flat outputs, ``v_true``, ``v_ref`` and ``v_hat`` are ``(T, p)``.

    Attributes:
        t: ``(T,)`` control instants ``k * control_dt``.
        x: ``(T, state_dim)`` true plant state.
        z_true: ``(T, n)`` true flat state.
        v_true: ``(T,)`` true flat input under the applied input.
        z_ref, v_ref: ``(T, n)``, ``(T,)`` reference flat state and input.
        u: ``(T,)`` applied input, held over ``[t_k, t_k + control_dt)``.
        u_commanded: ``(T,)`` the input the controller returned. The shipped controllers
            already clip to their own bounds, so this is the input before the *simulator's*
            clip to ``input_bounds`` only, not the controller's unconstrained input.
        saturated: ``(T,)`` whether the simulator's clip changed the input (``u !=
            u_commanded``); saturation inside the controller does not show here.
        measurements: ``(T, k)`` sensor samples (NaN where dropped; ``k = 0`` without sensor).
        z_hat: ``(T, n)`` flat state the controller saw (``z_true`` without estimator).
        v_hat: ``(T,)`` estimated flat input (NaN without estimator).
        updated: ``(T,)`` whether the estimator accepted the sample (False without one).
        clf_condition: ``(T,)`` float: 1.0 where condition (7) holds on the true plant, 0.0
            where it is violated, NaN when the controller has no ``clf``.
        diagnostics: each key the controller returned, stacked into a ``(T,)`` array
            (NaN or None at steps where a key was missing).
    """

    t: FloatArray
    x: FloatArray
    z_true: FloatArray
    v_true: FloatArray
    z_ref: FloatArray
    v_ref: FloatArray
    u: FloatArray
    u_commanded: FloatArray
    saturated: NDArray[np.bool_]
    measurements: FloatArray
    z_hat: FloatArray
    v_hat: FloatArray
    updated: NDArray[np.bool_]
    clf_condition: FloatArray
    diagnostics: dict[str, NDArray[Any]]


def _positive(name: str, value: float) -> float:
    number = float(value)
    if not (math.isfinite(number) and number > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return number


def _ratio(numerator: float, denominator: float, message: str) -> int:
    ratio = numerator / denominator
    count = round(ratio)
    if count < 1 or abs(ratio - count) > 1e-9 * max(ratio, 1.0):
        raise ValueError(message)
    return count


def _is_numeric(value: Any) -> bool:
    """A number, or a numeric (bool, integer, float) array such as a per-channel diagnostic."""
    if isinstance(value, np.ndarray):
        return value.dtype.kind in "biuf"
    return isinstance(value, (int, float, np.number))


def _stack_values(values: list[Any]) -> NDArray[Any]:
    """One key's values over the steps as an array; a missing (None) value is NaN for a
    numeric key, None otherwise. Per-channel values (arrays of one shape, e.g. ``(m,)``)
    stack to ``(T, m)``."""
    types = set(map(type, values))
    if all(issubclass(kind, (int, float, np.number, type(None))) for kind in types):
        # numbers or None only (the common case, one pass): what the general rule gives
        return np.asarray([np.nan if value is None else value for value in values])
    present = [value for value in values if value is not None]
    numeric = all(_is_numeric(value) for value in present)
    numeric = numeric and len({np.shape(value) for value in present}) <= 1
    if numeric and len(present) < len(values):
        missing = np.full(np.shape(present[0]), np.nan) if present else np.nan
        values = [missing if value is None else value for value in values]
    return np.asarray(values) if numeric else np.asarray(values, dtype=object)


def _stack_diagnostics(rows: list[dict[str, Any]]) -> dict[str, NDArray[Any]]:
    """Stack per-step dicts into arrays, key by key (:func:`_stack_values`)."""
    keys = list(dict.fromkeys(key for row in rows for key in row))
    return {key: _stack_values([row.get(key) for row in rows]) for key in keys}


def _stack_batch_diagnostics(
    steps: list[dict[str, Any]], batch: int
) -> list[dict[str, NDArray[Any]]]:
    """Per rollout, :func:`_stack_diagnostics` of its rows ``{key: steps[k][key][i]}``.

    A key given at every step as arrays of one shape is stacked once for the whole batch; when
    its entries are what :func:`_stack_values` counts as numbers (integer or float scalars, or
    numeric per-channel arrays -- a ``numpy.bool_`` scalar is not), rollout ``i``'s slice is
    already its result (no value can be missing).
    """
    stacked: list[dict[str, NDArray[Any]]] = [{} for _ in range(batch)]
    for key in dict.fromkeys(key for step in steps for key in step):
        columns = [step.get(key) for step in steps]
        first = columns[0]
        if isinstance(first, np.ndarray) and all(
            isinstance(column, np.ndarray) and column.shape == first.shape for column in columns
        ):
            table = np.stack(columns, axis=1)  # (B, T, ...)
            kind = table.dtype.kind
            numeric = kind in "iuf" or (kind == "b" and table.ndim > 2)
            for i, rollout in enumerate(stacked):
                rollout[key] = table[i].copy() if numeric else _stack_values(list(table[i]))
        else:
            for i, rollout in enumerate(stacked):
                rollout[key] = _stack_values([None if c is None else c[i] for c in columns])
    return stacked


def _clf_condition(
    controller: Any, z: FloatArray, v: FloatArray, z_ref: FloatArray, v_ref: FloatArray
) -> FloatArray:
    """Condition (7) on the true flat state ``z`` and flat input ``v``: 1.0, 0.0 or NaN."""
    clf = getattr(controller, "clf", None)
    if clf is None:
        return np.full(z.shape[:-1], np.nan)
    if v.ndim == z.ndim:  # several flat outputs: the block-diagonal chains
        e = z - z_ref
        e_dot = e @ clf.A.T + (v - v_ref) @ clf.B.T
    else:
        z_dot = np.concatenate([z[..., 1:], v[..., None]], axis=-1)
        z_ref_dot = np.concatenate([z_ref[..., 1:], v_ref[..., None]], axis=-1)
        e, e_dot = z - z_ref, z_dot - z_ref_dot
    holds = clf.decrease_holds(e, e_dot, tol=CLF_TOLERANCE, rtol=CLF_TOLERANCE)
    return holds.astype(np.float64)


def _flat_inputs(v: FloatArray) -> FloatArray:
    """Flat inputs ``(B,)`` or ``(B, p)`` as the trailing block of ``s = [z, v]``: ``(B, 1)`` or ``(B, p)``."""
    return v[:, None] if v.ndim == 1 else v


class _Estimation:
    """The rollouts' estimators, stepped together.

    The :class:`~flatgp_torch.estimation.FlatStateEKF` filters of one flat order and sensor
    model form one :class:`~flatgp_torch.batch_estimation.BatchFlatStateEKF` (a row's numbers
    do not depend on the batch, so a batched rollout equals a lone one bit for bit); any other
    :class:`Estimator`, and a filter whose sensor is not a :class:`~flatgp_torch.sensors.Sensor`
    (whose ``h`` may not take a batch), is called alone.
    """

    def __init__(self, estimators: Sequence[Estimator]) -> None:
        groups: dict[tuple[Any, ...], list[tuple[int, FlatStateEKF]]] = {}
        self.others: list[tuple[int, Estimator]] = []
        for i, estimator in enumerate(estimators):
            if type(estimator) is FlatStateEKF and isinstance(estimator.sensor, Sensor):
                key = (estimator.flat_orders, estimator.sensor)
                groups.setdefault(key, []).append((i, estimator))
            else:
                self.others.append((i, estimator))
        self.batches = [
            (np.array([i for i, _ in group]), BatchFlatStateEKF([f for _, f in group]))
            for group in groups.values()
        ]

    def update(
        self, y: FloatArray, updated: NDArray[np.bool_], z_hat: FloatArray, v_hat: FloatArray
    ) -> None:
        """Update with ``y`` (B, k); write the outcome and estimates into the other arrays."""
        for rows, batch in self.batches:
            updated[rows] = batch.update(y[rows])
            z_hat[rows], v_hat[rows] = batch.z, batch.v
        for i, estimator in self.others:
            updated[i] = estimator.update(y[i])
            z_hat[i], v_hat[i] = estimator.z, estimator.v

    def predict(self, v_inputs: FloatArray | None) -> None:
        """Predict with the nominal flat inputs ``v_inputs`` (B,) or (B, p), or ``None``."""
        for rows, batch in self.batches:
            batch.predict(None if v_inputs is None else v_inputs[rows])
        for i, estimator in self.others:
            if v_inputs is None:
                estimator.predict(None)
            else:
                estimator.predict(float(v_inputs[i]) if v_inputs.ndim == 1 else v_inputs[i])

    def write_back(self) -> None:
        """Leave every batched filter in its final state."""
        for _, batch in self.batches:
            batch.write_back()


def _run(
    plant: FlatSystem,
    controller: Any,
    references: Sequence[Reference],
    x0: FloatArray | None,
    *,
    duration: float,
    control_dt: float,
    sim_dt: float,
    sensor: Sensor | None,
    estimators: Sequence[Estimator] | None,
    seeds: Sequence[int],
    input_bounds: InputBounds,
    process_model: FlatSystem | None,
    batched_controller: bool,
) -> list[Rollout]:
    """Simulate ``len(references)`` independent rollouts in lockstep (arrays ``(B, ...)``)."""
    duration = _positive("duration", duration)
    control_dt = _positive("control_dt", control_dt)
    sim_dt = _positive("sim_dt", sim_dt)
    substeps = _ratio(
        control_dt,
        sim_dt,
        f"control_dt ({control_dt}) must be an integer multiple of sim_dt ({sim_dt})",
    )
    steps = _ratio(
        duration,
        control_dt,
        f"duration ({duration}) must be an integer multiple of control_dt ({control_dt})",
    )
    if estimators is not None and sensor is None:
        raise ValueError("estimator needs a sensor: pass sensor= as well")
    for reference in references:
        if not isinstance(reference, Reference):
            raise TypeError(f"reference must be a Reference, got {type(reference).__name__}")
    m = plant.num_inputs
    bounds = check_input_bounds(plant.input_bounds if input_bounds is None else input_bounds, m)
    if m == 1:
        u_min, u_max = (-np.inf, np.inf) if bounds is None else bounds
    else:
        pairs = np.array(bounds if bounds is not None else [(-np.inf, np.inf)] * m)
        u_min, u_max = pairs[:, 0], pairs[:, 1]
    input_shape = () if m == 1 else (m,)

    batch, n = len(references), plant.flat_order
    orders = n if plant.num_outputs == 1 else plant.flat_orders
    t = np.arange(steps) * control_dt
    references = [TabulatedReference(reference, t, orders) for reference in references]
    z_ref = np.stack([reference.table[0] for reference in references])
    v_ref = np.stack([reference.table[1] for reference in references])
    if x0 is None:
        x = np.asarray(plant.flat_to_state(z_ref[:, 0]), dtype=np.float64)
    else:
        x = np.array(x0, dtype=np.float64)
        if x.shape != (batch, plant.state_dim) or not np.all(np.isfinite(x)):
            raise ValueError(
                f"x0 must be {plant.state_dim} finite values per rollout, got shape {x.shape[1:]}"
            )

    k_dim = 0 if sensor is None else sensor.dim
    xs = np.empty((batch, steps, plant.state_dim))
    z_true, z_hat = np.empty((batch, steps, n)), np.empty((batch, steps, n))
    u_cmd, u_app = np.empty((batch, steps, *input_shape)), np.empty((batch, steps, *input_shape))
    v_hat = np.full((batch, steps, *v_ref.shape[2:]), np.nan)
    measurements = np.empty((batch, steps, k_dim))
    updated = np.zeros((batch, steps), dtype=bool)
    rows: list[list[dict[str, Any]]] = [[] for _ in range(batch)]  # compute's diagnostics
    batch_rows: list[dict[str, Any]] = []  # compute_batch's, one dict of (B, ...) per step
    rngs = [np.random.default_rng(seed) for seed in seeds]

    controller.reset()
    u_previous = np.zeros((batch, *input_shape))
    estimation = None
    if estimators is not None:
        z0 = np.asarray(plant.state_to_flat(x), dtype=np.float64)
        model = plant if process_model is None else process_model
        s0 = np.concatenate([z0, _flat_inputs(model.flat_input(z0, u_previous))], axis=-1)
        for estimator, s in zip(estimators, s0, strict=True):
            estimator.reset(s)
        estimation = _Estimation(estimators)

    for k in range(steps):
        z = np.asarray(plant.state_to_flat(x), dtype=np.float64)
        xs[:, k], z_true[:, k] = x, z
        if sensor is not None:
            s = np.concatenate([z, _flat_inputs(plant.flat_input(z, u_previous))], axis=-1)
            if isinstance(sensor, Sensor):
                measurements[:, k] = sensor.measure_each(s, rngs)
            else:  # a stand-in with only measure(s (n + p,), rng)
                measurements[:, k] = [sensor.measure(s[i], rngs[i]) for i in range(batch)]
        if estimation is not None:
            estimation.update(measurements[:, k], updated[:, k], z_hat[:, k], v_hat[:, k])
        else:
            z_hat[:, k] = z

        if batched_controller:
            command, batch_diagnostics = controller.compute_batch(
                t[k], z_hat[:, k].copy(), references
            )
            u_cmd[:, k] = command
            batch_rows.append(
                {
                    key: value.copy() if isinstance(value, np.ndarray) else value
                    for key, value in batch_diagnostics.items()
                }
            )
        else:
            for i in range(batch):
                command, step_diagnostics = controller.compute(
                    t[k], z_hat[i, k].copy(), references[i]
                )
                u_cmd[i, k] = command
                rows[i].append(dict(step_diagnostics))
        if not np.all(np.isfinite(u_cmd[:, k])):
            raise ValueError(
                f"controller returned a non-finite input {u_cmd[:, k].tolist()} at t = {t[k]:g}"
            )
        u = np.clip(u_cmd[:, k], u_min, u_max)
        u_app[:, k] = u

        x = integrate_hold(plant, x, u, sim_dt, substeps)
        if not np.all(np.isfinite(x)):
            raise FloatingPointError(f"plant state became non-finite after t = {t[k]:g}")
        if estimation is not None:
            v_inputs = None if process_model is None else process_model.flat_input(z_hat[:, k], u)
            estimation.predict(v_inputs)
        u_previous = u
    if estimation is not None:
        estimation.write_back()

    v_true = np.asarray(plant.flat_input(z_true, u_app), dtype=np.float64)
    clf_condition = _clf_condition(controller, z_true, v_true, z_ref, v_ref)
    if batched_controller:
        diagnostics = _stack_batch_diagnostics(batch_rows, batch)
    else:
        diagnostics = [_stack_diagnostics(rollout_rows) for rollout_rows in rows]
    return [
        Rollout(
            t=t.copy(),
            x=xs[i],
            z_true=z_true[i],
            v_true=v_true[i],
            z_ref=z_ref[i],
            v_ref=v_ref[i],
            u=u_app[i],
            u_commanded=u_cmd[i],
            saturated=u_app[i] != u_cmd[i],
            measurements=measurements[i],
            z_hat=z_hat[i],
            v_hat=v_hat[i],
            updated=updated[i],
            clf_condition=clf_condition[i],
            diagnostics=diagnostics[i],
        )
        for i in range(batch)
    ]


def simulate(
    plant: FlatSystem,
    controller: Any,
    reference: Reference,
    *,
    duration: float,
    control_dt: float,
    sim_dt: float,
    x0: ArrayLike | None = None,
    sensor: Sensor | None = None,
    estimator: Estimator | None = None,
    seed: int = 0,
    input_bounds: InputBounds = None,
    process_model: FlatSystem | None = None,
) -> Rollout:
    """Simulate ``controller`` tracking ``reference`` on the true ``plant`` for ``duration`` s.

    Args:
        plant: the TRUE system (integrated by RK4 at ``sim_dt``).
        controller: has ``reset()``, ``compute(t, z_hat, reference) -> (u, diagnostics)``
            and optionally ``clf``, a :class:`~flatgp_torch.control.clf.ClfDesign` (for
            :attr:`Rollout.clf_condition`); ``reset`` is
            called once before the first step.
        reference: the trajectory to track.
        duration: simulated time [s], an integer multiple of ``control_dt``.
        control_dt: controller, sensor and estimator period [s], a multiple of ``sim_dt``.
        sim_dt: RK4 step [s].
        x0: initial plant state; default ``plant.flat_to_state(z_ref(0))`` (on the reference).
        sensor: measurement model; its samples are recorded even without an estimator.
        estimator: closes the loop through ``sensor`` (see the module docstring); it is
            reset to :math:`s_0 = [z(0), \\hat\\psi(z(0), 0)]` with :math:`\\hat\\psi` of
            ``process_model`` (of the plant when there is none).
        seed: seed of ``numpy.random.default_rng`` for the sensor noise and dropout.
        input_bounds: ``(u_min, u_max)``; default ``plant.input_bounds`` (None: unbounded).
            For ``m > 1`` inputs, one ``(u_min, u_max)`` pair or ``None`` per input.
        process_model: model whose flat input :math:`\\hat\\psi(\\hat z_k, u_k)` is passed
            to ``estimator.predict`` (e.g. the nominal system) and which gives the
            estimator's initial :math:`v_0`; default ``None``.

    Raises:
        ValueError: a non-positive or incommensurate time step, a wrong ``x0``, an
            estimator without sensor, or a controller returning a non-finite input.
        FloatingPointError: the plant state diverged to inf/NaN.
    """
    return _run(
        plant,
        controller,
        [reference],
        None if x0 is None else np.asarray(x0, dtype=np.float64)[None],
        duration=duration,
        control_dt=control_dt,
        sim_dt=sim_dt,
        sensor=sensor,
        estimators=None if estimator is None else [estimator],
        seeds=[seed],
        input_bounds=input_bounds,
        process_model=process_model,
        batched_controller=False,
    )[0]


def simulate_batch(
    plant: FlatSystem,
    controller: Any,
    references: Reference | Sequence[Reference],
    *,
    duration: float,
    control_dt: float,
    sim_dt: float,
    x0: ArrayLike | None = None,
    sensor: Sensor | None = None,
    estimators: Sequence[Estimator] | None = None,
    seeds: int | Sequence[int] = 0,
    input_bounds: InputBounds = None,
    process_model: FlatSystem | None = None,
) -> list[Rollout]:
    """Simulate ``B`` independent rollouts in lockstep; rollout ``i`` equals :func:`simulate`.

    Per-rollout arguments (any subset; their lengths define ``B`` and must agree):
    ``references`` as a sequence, ``x0`` as ``(B, state_dim)``, ``estimators`` (one per
    rollout), ``seeds`` as a sequence. Shared ones are a single ``Reference``, ``x0`` of
    shape ``(state_dim,)`` or ``None``, and an integer ``seeds`` (rollout ``i`` then uses
    ``seeds + i``). Rollout ``i`` is ``simulate(plant, controller, references[i],
    x0=x0[i], estimator=estimators[i], seed=seeds[i], ...)``.

    The plant is integrated for the whole batch at once, and so are the sensor and the
    ``FlatStateEKF`` estimators (module docstring). The controller is batched when it
    has ``compute_batch(t, z_hat (B, n), references) -> (u (B,) or (B, m), {key: (B, ...) array})``, which
    must treat rows independently; otherwise ``compute`` is called once per rollout, which is
    equivalent to separate runs only for controllers whose ``compute`` depends on its
    arguments alone (``reset`` is called once for the batch).
    """
    sizes: dict[str, int] = {}
    if not isinstance(references, Reference):
        sizes["references"] = len(references)
    initial = None if x0 is None else np.asarray(x0, dtype=np.float64)
    if initial is not None and initial.ndim == 2:
        sizes["x0"] = initial.shape[0]
    if estimators is not None:
        sizes["estimators"] = len(estimators)
    if not isinstance(seeds, (int, np.integer)):
        sizes["seeds"] = len(seeds)
    if not sizes:
        raise ValueError(
            "simulate_batch needs a per-rollout argument (references, x0, estimators or seeds)"
        )
    if len(set(sizes.values())) > 1:
        raise ValueError(f"per-rollout arguments disagree on the batch size: {sizes}")
    batch = next(iter(sizes.values()))
    if isinstance(references, Reference):
        references = [references] * batch
    if initial is not None and initial.ndim == 1:
        initial = np.broadcast_to(initial, (batch, initial.shape[0]))
    if isinstance(seeds, (int, np.integer)):
        seeds = [int(seeds) + i for i in range(batch)]
    return _run(
        plant,
        controller,
        list(references),
        initial,
        duration=duration,
        control_dt=control_dt,
        sim_dt=sim_dt,
        sensor=sensor,
        estimators=estimators,
        seeds=list(seeds),
        input_bounds=input_bounds,
        process_model=process_model,
        batched_controller=hasattr(controller, "compute_batch"),
    )
