r"""The training experiment: the GP's training data, collected as in the paper (Sec. V).

The nominal model's feedback-linearising LQR (:class:`~flatgp_torch.control.NominalLQR`)
tracks the training reference on the *true* plant for ``training.duration`` seconds (paper:
5 s of :math:`t \sin t`); every setting comes from the built
:class:`~flatgp_torch.pipelines.components.Components` and their config. As in the paper the controller sees the true flat state (optionally the
online :class:`~flatgp_torch.estimation.FlatStateEKF` instead, ``estimator_in_loop``); the
noisy sensor samples are recorded either way, and the GP's inputs and targets come from an
offline EKF pass over them followed by RTS smoothing, started from what is known at
:math:`t = 0` (:math:`s_0 = [z_{ref}(0), \hat\psi(z_{ref}(0), u_0)]`). The offline pass uses
only what an experimenter has: the recorded measurements, the applied inputs and the nominal
model (with ``nominal_input``, evaluated at the pass's own filtered estimates), never the
simulator's states.

The EKF's :math:`v` at sample :math:`k` is the flat input under the input held over the
*preceding* step, :math:`v(t_k^-) = \psi(z(t_k), u_{k-1})` (see :mod:`flatgp_torch.estimation`,
and the simulator measures exactly this), so the training triples are

.. math::

    \bigl(\hat z_k,\ u_{k-1},\ \hat v_k\bigr), \qquad
    \hat v_k \approx \psi(z(t_k), u_{k-1}), \qquad k = 1, \dots, T - 1:

each target is paired with the flat state at which it holds and with the input that produced
it. Sample 0 (under the simulator's convention :math:`u_{-1} = 0`) is left out, also from the
RMSE. ``z_true`` and ``v_true`` = :math:`\psi(z_{true}(t_k), u_{k-1})` of the true plant are
kept for diagnostics only. ``num_points`` samples are kept, evenly spaced in time
(deterministic; the first and the last candidate are always kept). The result is a
:class:`~flatgp_torch.data.TrainingData` (the dataset file format).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from flatgp_torch.control.controllers import NominalLQR
from flatgp_torch.data import TrainingData, evenly_spaced_indices
from flatgp_torch.estimation import FlatEstimate, rts_smooth
from flatgp_torch.pipelines.components import Components, reference_from_config
from flatgp_torch.simulation import simulate

__all__ = [
    "TARGETS",
    "collect_split",
    "collect_training_data",
    "estimation_rmse",
    "split_indices",
    "subset",
    "with_targets",
]

#: The training sets of ``training.targets``: the estimates, or the simulator's truth.
TARGETS = ("ekf", "exact")


def estimation_rmse(
    estimate: FlatEstimate, z_true: ArrayLike, v_true: ArrayLike
) -> dict[str, float]:
    r"""Root-mean-square error of every entry of :math:`\hat s = [\hat z, \hat v]`.

    Keys ``"z0"``, ..., ``"z{n-1}"`` (the flat state) and ``"v"`` (``"v0"``, ..., ``"v{p-1}"``
    for :math:`p > 1` flat outputs).
    """
    z_true = np.asarray(z_true, dtype=np.float64)
    v_true = np.asarray(v_true, dtype=np.float64)
    truth = np.column_stack([z_true, v_true])
    if truth.shape != estimate.s.shape:
        raise ValueError(f"truth has shape {truth.shape}, the estimate {estimate.s.shape}")
    errors = np.sqrt(np.mean((estimate.s - truth) ** 2, axis=0))
    outputs = ["v"] if v_true.ndim == 1 else [f"v{i}" for i in range(v_true.shape[1])]
    names = [f"z{i}" for i in range(z_true.shape[1])] + outputs
    return {name: float(value) for name, value in zip(names, errors, strict=True)}


def collect_training_data(
    components: Components,
    *,
    num_points: int | None = None,
    estimator_in_loop: bool = False,
    input_bounds: tuple[float, float] | None = None,
    metadata: Mapping[str, Any] | None = None,
    estimate: bool = True,
) -> TrainingData:
    r"""Run the paper's training experiment of ``components`` and return the training set.

    The plant, nominal model, LQR/CLF, sensor and EKF are the components'; the reference,
    duration, rates and noise seed are the config's ``training`` section, the EKF settings
    (``process_noise``, ``smooth``, ``nominal_input``) its ``ekf`` section.

    Args:
        components: the built plant, nominal model, CLF, sensor and EKF of a config.
        num_points: training points kept, evenly spaced (``None``: all ``T - 1``).
        estimator_in_loop: the controller sees the online EKF's :math:`\hat z` instead of the
            true :math:`z`.
        input_bounds: ``(u_min, u_max)`` saturation of the controller, or ``None``.
        metadata: extra JSON-serialisable provenance (e.g. the config hash), stored as
            ``provenance["metadata"]``.
        estimate: run the sensors and the offline EKF pass. Without (only ``exact`` targets
            are wanted) the rollout has no sensor, ``z``/``v`` are the simulator's truth (as
            :func:`with_targets` ``"exact"`` makes them) and ``rmse`` is empty.

    Returns:
        The training set; its ``rmse`` has keys ``"filtered_z0"``, ..., ``"filtered_v"`` and
        ``"smoothed_z0"``, ..., ``"smoothed_v"`` (offline pass, samples ``1 .. T - 1``).
    """
    if estimator_in_loop and not estimate:
        raise ValueError("estimator_in_loop needs estimate=True (the EKF and its sensors)")
    plant, nominal, clf = components.plant, components.nominal, components.clf
    training, settings = components.config.training, components.config.ekf
    reference = reference_from_config(training.reference, "training.reference")
    sensor = components.sensor() if estimate else None
    bounds = None if input_bounds is None else (float(input_bounds[0]), float(input_bounds[1]))
    ekf = components.ekf(training.control_dt) if estimate else None
    rollout = simulate(
        plant,
        NominalLQR(nominal, clf, bounds),
        reference,
        duration=training.duration,
        control_dt=training.control_dt,
        sim_dt=training.sim_dt,
        sensor=sensor,
        estimator=ekf if estimator_in_loop else None,
        seed=training.seed,
        input_bounds=bounds,
        process_model=nominal if settings.nominal_input and estimate else None,
    )
    later = slice(1, None)
    keep = evenly_spaced_indices(rollout.t.shape[0] - 1, num_points)
    v_true = np.asarray(plant.flat_input(rollout.z_true[later], rollout.u[:-1]), dtype=np.float64)
    provenance = {
        "plant": plant.to_spec(),
        "nominal": nominal.to_spec(),
        "reference": type(reference).__name__,
        "sensor": None,
        "lqr": {"Q": np.asarray(clf.Q).tolist(), "R": np.asarray(clf.R).tolist()},
        "duration": float(training.duration),
        "control_dt": float(training.control_dt),
        "sim_dt": float(training.sim_dt),
        "seed": int(training.seed),
        "estimator_in_loop": bool(estimator_in_loop),
        "input_bounds": None if bounds is None else list(bounds),
        "num_samples": int(rollout.t.shape[0]),
        "metadata": dict(metadata or {}),
    }
    if ekf is None:
        return TrainingData(
            t=rollout.t[later][keep],
            z=rollout.z_true[later][keep],
            u=rollout.u[:-1][keep],
            v=v_true[keep],
            z_true=rollout.z_true[later][keep],
            v_true=v_true[keep],
            provenance={**provenance, "estimated": False},
        )
    # Offline pass from what the experimenter knows at t = 0: the reference, the nominal model
    # and the first applied input.
    z_ref0, _ = reference.flat(0.0, components.flat_orders)
    ekf.reset(np.append(z_ref0, nominal.flat_input(z_ref0, rollout.u[0])))
    # With nominal_input the pass predicts nu_k = psi_hat(z_hat_{k|k}, u_k) from its own
    # filtered estimates: it uses the measurements and the applied inputs only.
    process = {"process_model": nominal, "inputs": rollout.u} if settings.nominal_input else {}
    filtered = ekf.run(rollout.measurements, **process)
    smoothed = rts_smooth(filtered)
    estimates = smoothed if settings.smooth else filtered

    # The EKF's v at sample k is psi(z(t_k), u_{k-1}), as the simulator measures it. Sample 0
    # (under the simulator's u_{-1} = 0) pairs with no applied input: it is left out.
    rmse = {
        f"{label}_{key}": value
        for label, result in (("filtered", filtered), ("smoothed", smoothed))
        for key, value in estimation_rmse(
            FlatEstimate(result.s[later], result.P[later]), rollout.z_true[later], v_true
        ).items()
    }
    provenance.update(
        sensor={
            "kind": type(sensor).__name__,
            "noise_std": np.asarray(sensor.noise_std).tolist(),
            "dropout": float(sensor.dropout),
        },
        process_noise=float(settings.process_noise),
        smooth=bool(settings.smooth),
        nominal_input=bool(settings.nominal_input),
        skipped_updates=int(ekf.skipped_updates),
        estimated=True,
    )
    return TrainingData(
        t=rollout.t[later][keep],
        z=estimates.z[later][keep],
        u=rollout.u[:-1][keep],
        v=estimates.v[later][keep],
        z_true=rollout.z_true[later][keep],
        v_true=v_true[keep],
        rmse=rmse,
        provenance=provenance,
    )


def with_targets(data: TrainingData, targets: str) -> TrainingData:
    r"""The training set of ``targets`` (:data:`TARGETS`) from a collected run.

    ``ekf``: ``data`` as collected, :math:`(\hat z_k, u_{k-1}) \to \hat v_k`. ``exact``: the
    simulator's true flat state and flat input at the same samples,
    :math:`(z(t_k), u_{k-1}) \to \psi(z(t_k), u_{k-1})` (no sensor, no EKF: the paper's
    idealised training data); ``provenance["targets"]`` records which.
    """
    if targets not in TARGETS:
        raise ValueError(f"targets must be one of {list(TARGETS)}, got {targets!r}")
    provenance = {**data.provenance, "targets": targets}
    if targets == "ekf" and data.provenance.get("estimated") is False:
        raise ValueError("ekf targets need a training run collected with its EKF pass")
    if targets == "ekf":
        return dataclasses.replace(data, provenance=provenance)
    return dataclasses.replace(data, z=data.z_true, v=data.v_true, provenance=provenance)


def split_indices(
    available: int, num_train: int, num_held_out: int
) -> tuple[np.ndarray, np.ndarray]:
    """Training and held-out indices of ``range(available)`` time-ordered samples.

    The held-out indices are the last ``num_held_out``; the ``num_train`` training indices are
    evenly spaced over the ones before them (first and last included), both sorted.
    """
    if not 1 <= num_held_out <= available - 2:
        raise ValueError(f"num_held_out must be in [1, {available - 2}], got {num_held_out}")
    before = available - num_held_out
    if not 2 <= num_train <= before:
        raise ValueError(f"num_train must be in [2, {before}], got {num_train}")
    return evenly_spaced_indices(before, num_train), np.arange(before, available)


def subset(data: TrainingData, index: np.ndarray) -> TrainingData:
    """The samples ``index`` of ``data`` (rmse and provenance kept)."""
    arrays = {name: getattr(data, name)[index] for name in ("t", "z", "u", "v", "z_true", "v_true")}
    return dataclasses.replace(data, **arrays)


def collect_split(
    components: Components, config_hash: object, dataset: Path, estimate: bool = True
) -> tuple[TrainingData, TrainingData, TrainingData]:
    """The training run (:func:`collect_training_data`), its training subset (saved to
    ``dataset``) and its held-out block (:func:`split_indices` of the ``training`` section)."""
    training = components.config.training
    full = collect_training_data(
        components, metadata={"config_hash": config_hash}, estimate=estimate
    )
    train_index, held_out_index = split_indices(
        full.num_points, training.num_points, training.num_held_out
    )
    data = subset(full, train_index)
    data.save(dataset)
    return full, data, subset(full, held_out_index)
