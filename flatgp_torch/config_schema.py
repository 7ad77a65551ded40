r"""The config schema: one frozen dataclass per section, defaults from their single owners.

Filter defaults come from :class:`~flatgp_torch.control.settings.FilterSettings`, GP defaults
from :mod:`flatgp_torch.gp.defaults`. Each ``__post_init__`` holds the cross-field rules of its
section (timing, Nyquist rate, seeds, bounds, output path) and raises :class:`ConfigError` with
a key relative to the section; :func:`flatgp_torch.schema.build` prefixes the path.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import PurePosixPath, PureWindowsPath
from typing import Any, Literal

from flatgp_torch.config_plant import (
    EkfConfig,
    LqrConfig,
    ReferenceConfig,
    SensorConfig,
    StateConstraintConfig,
    SystemConfig,
    input_bound_setting,
    is_per_channel,
)
from flatgp_torch.control.settings import FILTER_METHODS, FilterSettings
from flatgp_torch.gp.defaults import MAX_CHOLESKY_SIZE, OUTPUTSCALE_LOWER_BOUND
from flatgp_torch.schema import (
    ALL_POSITIVE,
    NON_EMPTY,
    POSITIVE,
    SchemaError,
    at_least,
    check,
)

__all__ = [
    "SEED_LIMIT",
    "ConfigError",
    "ControllerConfig",
    "EkfConfig",
    "EvaluationConfig",
    "ExecutionConfig",
    "ExperimentConfig",
    "GpConfig",
    "KernelConfig",
    "LqrConfig",
    "OutputConfig",
    "OutputscalePriorConfig",
    "ReferenceConfig",
    "ScenarioConfig",
    "SensorConfig",
    "StateConstraintConfig",
    "SystemConfig",
    "TrainingConfig",
    "default_controllers",
]


class ConfigError(SchemaError):
    """An invalid configuration; the message is one line naming the dotted key path."""


#: Seeds must lie in ``[0, SEED_LIMIT)``: the int64 range that numpy's ``default_rng``, torch's
#: ``manual_seed`` and the int64 columns of the results all accept.
SEED_LIMIT = 2**63

_SEED = check("in [0, 2^63)", lambda v: 0 <= v < SEED_LIMIT)
_SEEDS = check(
    "a non-empty list of distinct integers in [0, 2^63)",
    lambda v: len(v) > 0 and min(v) >= 0 and max(v) < SEED_LIMIT and len(set(v)) == len(v),
)
_NON_NEGATIVE_ALL = check(
    "a non-empty list of numbers >= 0", lambda v: len(v) > 0 and min(v) >= 0.0
)
_DISTINCT = check(
    "a non-empty list of distinct entries", lambda v: len(v) > 0 and len(set(v)) == len(v)
)


# ---------------------------------------------------------------------------------------------
# schema
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrainingConfig:
    """Training-data collection: the nominal LQR tracks ``reference`` for ``duration`` s.

    The plant is integrated at ``sim_dt`` and the controller and sensors run at ``control_dt``
    (an integer multiple), giving :attr:`num_samples` estimated samples (one per control step
    after the first). The last :attr:`num_held_out` of them, a contiguous block at the end of
    the run, are held out to measure the GP's accuracy away from its data; ``num_points``
    evenly spaced samples of the run before that block train the GP.

    ``targets`` lists the training sets fitted, one posterior each: ``ekf`` (the EKF/RTS
    estimates of the flat state and flat input from the noisy sensors) and ``exact`` (the
    simulator's true flat state and flat input, no sensor: the paper's idealised setting). The
    first is the run's main posterior; evaluation feeds the ``true`` panel the ``exact``
    posterior and the ``ekf`` panel the ``ekf`` one when the run has them.

    ``seeds``, when set, trains one posterior per seed (each seed draws its own sensor noise
    and GP initialisation) and replaces ``seed``; left out it is ``[seed]``. A run trains one
    posterior per (training seed, target) pair.
    """

    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    duration: float = field(default=6.25, metadata=POSITIVE)
    control_dt: float = field(default=0.01, metadata=POSITIVE)
    sim_dt: float = field(default=0.001, metadata=POSITIVE)
    num_points: int = field(default=250, metadata=at_least(2))
    held_out_fraction: float = field(default=0.2, metadata=check("in (0, 1)", lambda v: 0 < v < 1))
    seed: int = field(default=0, metadata=_SEED)
    targets: tuple[Literal["ekf", "exact"], ...] = field(
        default=("ekf", "exact"), metadata=_DISTINCT
    )
    seeds: tuple[int, ...] | None = field(default=None, metadata=_SEEDS)

    @property
    def training_seeds(self) -> tuple[int, ...]:
        """The seeds of the posteriors to train: ``seeds``, else ``(seed,)``."""
        return self.seeds if self.seeds is not None else (self.seed,)

    @property
    def num_samples(self) -> int:
        """Estimated samples of the training run: one per control step after the first."""
        return round(self.duration / self.control_dt) - 1

    @property
    def num_held_out(self) -> int:
        """Length of the held-out block at the end of the run: ``round(held_out_fraction *
        num_samples)``, at least one sample."""
        return max(1, round(self.held_out_fraction * self.num_samples))

    def __post_init__(self) -> None:
        _check_timing(self.duration, self.control_dt, self.sim_dt)
        _check_below_nyquist("reference.omega", self.reference.max_omega, self.control_dt)
        available = self.num_samples - self.num_held_out
        if self.num_points > available:
            raise ConfigError(
                "num_points",
                f"must be <= the {available} samples before the held-out block (the last"
                f" {self.num_held_out} of {self.num_samples}), got {self.num_points}",
            )


def _is_multiple(total: float, step: float) -> bool:
    ratio = total / step
    return ratio >= 1 and math.isclose(ratio, round(ratio), rel_tol=0, abs_tol=1e-9)


def _check_timing(duration: float, control_dt: float, sim_dt: float) -> None:
    """``control_dt`` an integer multiple of ``sim_dt``, ``duration`` one of ``control_dt``."""
    if not _is_multiple(control_dt, sim_dt):
        raise ConfigError(
            "sim_dt", f"control_dt = {control_dt} must be an integer multiple of sim_dt = {sim_dt}"
        )
    if not _is_multiple(duration, control_dt):
        raise ConfigError(
            "duration",
            f"{duration} s must be an integer multiple of control_dt = {control_dt} s",
        )


def _check_below_nyquist(key: str, omega: float, control_dt: float) -> None:
    r"""A reference frequency :math:`\omega < \pi / \Delta t` (rad/s), the Nyquist rate of the
    controller's sampling; a faster reference is aliased, not tracked."""
    nyquist = math.pi / control_dt
    if not omega < nyquist:
        raise ConfigError(
            key,
            f"omega = {omega} rad/s is not below the Nyquist rate pi / control_dt = {nyquist:.6g}"
            " rad/s",
        )


@dataclass(frozen=True)
class OutputscalePriorConfig:
    r"""A prior on the prior std :math:`\sigma = \sqrt{\sigma^2}` of a kernel block (its
    outputscale :math:`\sigma^2`), with ``scale`` :math:`s` in the units of the block's function.

    ``half_normal``: :math:`p(\sigma) = \frac{2}{\sqrt{2\pi} s} e^{-\sigma^2 / (2 s^2)}`, so the
    fit's objective loses :math:`\sigma^2 / (2 s^2)` nats: linear in the outputscale, about
    nothing below :math:`s^2`. ``half_cauchy``: :math:`p(\sigma) = \frac{2}{\pi s (1 +
    \sigma^2 / s^2)}`, a loss of :math:`\log(1 + \sigma^2 / s^2)` nats, about
    :math:`2 \log(\sigma / s)` for :math:`\sigma \gg s` (heavier tails). The hyperparameters are
    then a MAP-II estimate, :math:`\max_\theta \log p(y \mid X, \theta) + \log p(\sigma)`, the
    outputscale keeps its ``Positive`` (softplus) constraint. For the :math:`\beta` block with the
    nominal mean the function is the input-gain residual :math:`\beta(z) - \hat\beta(z)`, so
    :math:`s` states how well the nominal gain is known, in the gain's units.
    """

    scale: float = field(metadata=POSITIVE)
    kind: Literal["half_normal", "half_cauchy"] = "half_normal"


@dataclass(frozen=True)
class KernelConfig:
    r"""One block of the control-affine kernel (10): ``ScaleKernel(RBF | Matern(nu))``.

    ``ard`` gives one lengthscale per flat-state coordinate. ``min_lengthscale`` bounds every
    lengthscale of the block below, :math:`\ell_d \ge \ell_{\min}` (``null``: the library's
    bound, ``gp.defaults.LENGTHSCALE_LOWER_BOUND`` = 1e-4, which also applies to smaller values), e.g.
    to keep the :math:`\beta` block from fitting the estimation noise of the targets.

    ``max_outputscale`` bounds the block's outputscale above, :math:`\sigma^2 \le
    \sigma^2_{\max}` (``null``: unbounded; it must exceed the library's lower bound
    ``gp.defaults.OUTPUTSCALE_LOWER_BOUND`` = 1e-6). With ``nominal_mean`` the block models the
    residual of the nominal model, a priori :math:`\beta(z) - \hat\beta(z) \sim
    \mathcal N(0, \sigma^2)`, so :math:`\sigma_{\max}` states how well the nominal input gain
    is known: the fit can no longer explain the data by a gain residual of many
    :math:`\sigma_{\max}` (e.g. one that flips the gain's sign) at no cost in prior probability.

    ``outputscale_prior`` (:class:`OutputscalePriorConfig`; ``null``: none, a maximum-likelihood
    fit) states the same softly: a prior density on :math:`\sigma` instead of a hard bound.
    """

    kind: Literal["rbf", "matern"] = "rbf"
    nu: Literal[0.5, 1.5, 2.5] = 2.5
    ard: bool = True
    min_lengthscale: float | None = field(default=None, metadata=POSITIVE)
    max_outputscale: float | None = field(default=None, metadata=POSITIVE)
    outputscale_prior: OutputscalePriorConfig | None = None

    def __post_init__(self) -> None:
        if self.max_outputscale is not None and self.max_outputscale <= OUTPUTSCALE_LOWER_BOUND:
            raise ConfigError(
                "max_outputscale",
                f"must be above the outputscale's lower bound {OUTPUTSCALE_LOWER_BOUND:g},"
                f" got {self.max_outputscale!r}",
            )


#: Optimiser steps of one fit: a bound that catches a typo (``1e23``) before a run that would
#: never end; a longer fit is a config of several runs.
MAX_ITERATIONS = 100_000
_ITERATIONS = check(f"in [1, {MAX_ITERATIONS}]", lambda v: 1 <= v <= MAX_ITERATIONS)


@dataclass(frozen=True)
class GpConfig:
    r"""The control-affine GP and its exact marginal-likelihood fit.

    With ``nominal_mean`` the prior mean is the nominal model,
    :math:`\hat\alpha(z) + \hat\beta(z) u`, so the GP learns only the residual.
    ``restarts`` differently initialised copies are trained as one batch; the best by final
    marginal likelihood is kept. The default fit is L-BFGS (``lr`` is its step length); the
    comparison with Adam is in ``docs/experiments.md``. Exact Cholesky is used up to
    ``max_cholesky_size`` points (default :data:`flatgp_torch.gp.defaults.MAX_CHOLESKY_SIZE`).
    The fit runs on ``threads`` torch/BLAS threads. ``calibrate_beta`` sets the SOCP's
    :math:`\beta^{1/2}` from the held-out block (:mod:`flatgp_torch.report.calibration`).

    ``inducing_points: M`` trains a :class:`~flatgp_torch.SparseControlAffineGP` with ``M``
    learned inducing points instead (``null``: the exact GP), maximising the ELBO on minibatches
    of ``batch_size`` rows (``null``: all rows; an exact GP has no minibatches, and L-BFGS's line
    search needs the same loss at every trial point, so no minibatches with ``lbfgs``);
    ``max_cholesky_size`` then bounds ``M``.
    """

    alpha_kernel: KernelConfig = field(default_factory=KernelConfig)
    beta_kernel: KernelConfig = field(default_factory=KernelConfig)
    nominal_mean: bool = True
    iterations: int = field(default=100, metadata=_ITERATIONS)
    lr: float = field(default=1.0, metadata=POSITIVE)
    restarts: int = field(default=4, metadata=at_least(1))
    optimizer: Literal["adam", "lbfgs"] = "lbfgs"
    dtype: Literal["float64", "float32"] = "float64"
    max_cholesky_size: int = field(default=MAX_CHOLESKY_SIZE, metadata=at_least(1))
    threads: int = field(default=1, metadata=at_least(1))
    inducing_points: int | None = field(default=None, metadata=at_least(1))
    batch_size: int | None = field(default=None, metadata=at_least(1))
    calibrate_beta: bool = False

    def __post_init__(self) -> None:
        if self.batch_size is not None and self.inducing_points is None:
            raise ConfigError(
                "batch_size", "minibatches need a sparse GP: set gp.inducing_points (null: exact)"
            )
        if self.batch_size is not None and self.optimizer == "lbfgs":
            raise ConfigError(
                "batch_size",
                "L-BFGS needs the full-data loss: use optimizer: adam or no batch_size",
            )
        if self.inducing_points is not None and self.inducing_points > self.max_cholesky_size:
            raise ConfigError(
                "inducing_points",
                f"{self.inducing_points} is more than max_cholesky_size={self.max_cholesky_size}",
            )


@dataclass(frozen=True)
class ControllerConfig:
    """A controller to evaluate: ``control.make_controller(name, **params)``.

    ``name`` and ``params`` are checked against the controller registry when the evaluation is
    prepared (:meth:`flatgp_torch.pipelines.components.Components.controller`).

    ``label`` names it in the results (default: ``name``), so one controller can appear twice
    with different parameters, e.g. the SOCP solved exactly and by cvxpy/Clarabel. ``seeds``,
    when set, restricts it to those evaluation (noise) seeds, ``max_training_seeds`` to the
    first that many posteriors of the training run (in ``training.seeds`` order; e.g. a
    timing-only entry whose decisions equal another entry's); the report names every controller
    that ran on fewer (training seed, noise seed) pairs than the others.
    """

    name: str
    label: str = ""
    params: Mapping[str, float | str | bool] = field(default_factory=dict)
    seeds: tuple[int, ...] | None = None
    max_training_seeds: int | None = field(default=None, metadata=at_least(1))

    def __post_init__(self) -> None:
        if not self.label:
            object.__setattr__(self, "label", self.name)


def default_controllers() -> tuple[ControllerConfig, ...]:
    """The paper's comparison: the nominal LQR, the closed form, the constrained QP and the SOCP
    filter each through both solver paths (the exact 1-D solver and cvxpy/Clarabel, as the paper
    timed them, on every seed), the robust LQR of [5] and this project's exact-bound variant.

    The SOCP parameters are the defaults of :class:`~flatgp_torch.control.settings.FilterSettings`.
    """
    settings = FilterSettings()
    shared = {"beta_half": settings.beta_half, "rho": settings.rho}
    clarabel = next(method for method in FILTER_METHODS if method != settings.method)
    return (
        ControllerConfig("nominal_lqr"),
        ControllerConfig("closed_form"),
        ControllerConfig("constrained_qp", params={"method": settings.method}),
        ControllerConfig(
            "constrained_qp", label=f"constrained_qp_{clarabel}", params={"method": clarabel}
        ),
        ControllerConfig("robust_lqr"),
        ControllerConfig("robust_lqr_exact"),
        ControllerConfig("socp", params={**shared, "method": settings.method}),
        ControllerConfig("socp", label=f"socp_{clarabel}", params={**shared, "method": clarabel}),
    )


@dataclass(frozen=True)
class ScenarioConfig:
    """A family of evaluation references: one reference per ``omegas`` entry, the other keys
    as in :class:`~flatgp_torch.config_plant.ReferenceConfig` (``amplitudes`` and
    ``omega_ratios`` for the plane references)."""

    kind: str = "t_sin"
    amplitude: float = 0.2
    omegas: tuple[float, ...] = field(default=(0.3, 0.5, 0.7, 0.9), metadata=ALL_POSITIVE)
    amplitudes: tuple[float, ...] | None = None
    omega_ratios: tuple[float, ...] | None = field(default=None, metadata=ALL_POSITIVE)

    def __post_init__(self) -> None:
        self.references()  # checks the plane-reference keys

    def references(self) -> tuple[ReferenceConfig, ...]:
        """One reference per ``omegas`` entry, in order."""
        return tuple(
            ReferenceConfig(self.kind, self.amplitude, omega, self.amplitudes, self.omega_ratios)
            for omega in self.omegas
        )


@dataclass(frozen=True)
class EvaluationConfig:
    r"""The evaluation grid: controller x scenario x omega x bounds x seed x state feedback.

    ``input_bounds`` lists the settings: ``null`` (unconstrained) or ``[u_min, u_max]``; the
    default constrained setting is the paper's :math:`|u| \le 15` on the quadrotor's commanded
    pitch, read as degrees (:math:`\pm 0.2618` rad; 15 rad is no pitch command). A plant of
    :math:`m > 1` inputs takes one entry per input instead, each ``[u_min, u_max]`` or ``null``
    (that channel unbounded), e.g. ``[null, [-0.26, 0.26]]``.
    ``state_feedback`` ``"ekf"`` closes the loop through sensors and the EKF, ``"true"`` feeds
    the true flat state (the paper's setting; noise-free, hence run for the first seed only).
    ``sweeps`` maps dotted config keys to lists of values; the grid is repeated for every
    point of their cartesian product (:mod:`flatgp_torch.pipelines.sweeps`).
    ``initial_state_std`` (one std per flat-state coordinate; ``null``: off) starts each
    rollout of noise seed ``s`` at the reference's flat state plus a Gaussian offset drawn
    from ``s`` (:func:`flatgp_torch.pipelines.rollout_tasks.initial_states`).
    ``timed_rollouts`` ``"all"``: every rollout times its controller's decisions, each
    controller querying the posterior itself; ``"first_seeds"``: only the rollouts of the first
    training seed and the first noise seed (of each controller entry) are timed; the others
    record no decision time, and those whose controller reads the forward GP share one batched
    posterior query per step (:mod:`flatgp_torch.pipelines.shared_queries`: the same decisions
    to rounding, at a fraction of the cost).
    """

    scenarios: tuple[ScenarioConfig, ...] = field(default=(ScenarioConfig(),), metadata=NON_EMPTY)
    input_bounds: tuple[Any, ...] = field(
        default=(None, (-math.radians(15.0), math.radians(15.0))), metadata=NON_EMPTY
    )
    duration: float = field(default=10.0, metadata=POSITIVE)
    control_dt: float = field(default=0.01, metadata=POSITIVE)
    sim_dt: float = field(default=0.001, metadata=POSITIVE)
    seeds: tuple[int, ...] = field(default=(0, 1, 2), metadata=_SEEDS)
    state_feedback: tuple[Literal["ekf", "true"], ...] = field(
        default=("ekf", "true"), metadata=_DISTINCT
    )
    sweeps: Mapping[str, tuple[Any, ...]] = field(default_factory=dict)
    initial_state_std: tuple[float, ...] | None = field(default=None, metadata=_NON_NEGATIVE_ALL)
    timed_rollouts: Literal["all", "first_seeds"] = "all"

    def __post_init__(self) -> None:
        _check_timing(self.duration, self.control_dt, self.sim_dt)
        for index, scenario in enumerate(self.scenarios):
            for position, reference in enumerate(scenario.references()):
                _check_below_nyquist(
                    f"scenarios.{index}.omegas.{position}", reference.max_omega, self.control_dt
                )
        settings = tuple(
            input_bound_setting(f"input_bounds.{index}", bounds)
            for index, bounds in enumerate(self.input_bounds)
        )
        if len({is_per_channel(bounds) for bounds in settings if bounds is not None}) > 1:
            raise ConfigError("input_bounds", "mixes [u_min, u_max] settings with per-input lists")
        object.__setattr__(self, "input_bounds", settings)


@dataclass(frozen=True)
class OutputConfig:
    """Run directories go to ``<runs_root>/<name>/<timestamp>/``; ``name`` defaults to the
    config file's stem. ``name`` is a relative path inside ``runs_root``: no absolute path, no
    ``..`` part."""

    runs_root: str = "runs"
    name: str = "experiment"

    def __post_init__(self) -> None:
        for flavour in (PurePosixPath, PureWindowsPath):
            path = flavour(self.name)
            if path.is_absolute() or path.anchor or ".." in path.parts:
                raise ConfigError(
                    "name", f"{self.name!r} must be a relative path inside runs_root (no '..')"
                )


_WORKERS = check(
    "'auto' or a positive integer",
    lambda v: v == "auto" or (isinstance(v, int) and not isinstance(v, bool) and v >= 1),
)


@dataclass(frozen=True)
class ExecutionConfig:
    """Where the independent tasks of a run (per-seed fits, rollout batches) execute.

    ``workers``: ``"auto"`` (the usable cores) or a count of processes; ``backend``:
    ``"local"`` processes or a ``"ray"`` cluster at ``ray_address`` (``null``: the
    ``RAY_ADDRESS`` environment variable, else a local Ray runtime). Results do not depend on
    either (:func:`flatgp_torch.execution.run_tasks`).
    """

    workers: Any = field(default=1, metadata=_WORKERS)
    backend: Literal["local", "ray"] = "local"
    ray_address: str | None = None


@dataclass(frozen=True)
class ExperimentConfig:
    """The whole experiment; see the module docstring for the sections.

    ``controllers`` left out (``None``) is :func:`default_controllers`; after construction it is
    always a tuple.
    """

    system: SystemConfig = field(default_factory=SystemConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    ekf: EkfConfig = field(default_factory=EkfConfig)
    lqr: LqrConfig = field(default_factory=LqrConfig)
    training: TrainingConfig = field(default_factory=TrainingConfig)
    gp: GpConfig = field(default_factory=GpConfig)
    controllers: tuple[ControllerConfig, ...] | None = field(default=None, metadata=NON_EMPTY)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    execution: ExecutionConfig = field(default_factory=ExecutionConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    state_constraints: tuple[StateConstraintConfig, ...] = ()

    def __post_init__(self) -> None:
        if self.controllers is None:
            object.__setattr__(self, "controllers", default_controllers())
        labels = [controller.label for controller in self.controllers]
        duplicates = sorted({label for label in labels if labels.count(label) > 1})
        if duplicates:
            raise ConfigError("controllers", f"duplicate controller labels {duplicates}")
        for index, controller in enumerate(self.controllers):
            extra = sorted(set(controller.seeds or ()) - set(self.evaluation.seeds))
            if extra:
                raise ConfigError(
                    f"controllers.{index}.seeds",
                    f"{extra} not among evaluation.seeds {list(self.evaluation.seeds)}",
                )
