r"""The GP fits of the training pipeline (torch side): the forward control-affine GP, exact or
sparse (``gp.inducing_points``), and the inverse GP of the robust LQR of [5], with the config's
optimiser, restarts and thread count, and the records the training summary keeps of each fit.

A plant of :math:`p > 1` flat outputs gets one exact GP per output, all outputs and restarts
trained as ONE batched model (:func:`~flatgp_torch.gp.multi_output.fit_multi_output`, Adam),
output :math:`i` with the prior mean :math:`\hat\alpha_i(z) + \hat\beta_i(z) u` of the nominal
model (``AffineMean.from_system(nominal, output=i)``); :func:`check_multi_output_gp` refuses the settings that fit does
not offer.
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from flatgp_torch.config import ConfigError, GpConfig, KernelConfig, OutputscalePriorConfig
from flatgp_torch.data import TrainingData
from flatgp_torch.gp.defaults import OUTPUTSCALE_LOWER_BOUND
from flatgp_torch.pipelines.components import Components

__all__ = [
    "block_kernel",
    "check_multi_output_gp",
    "fit_forward",
    "fit_inverse",
    "fit_multi_output_forward",
    "fit_summary",
    "fit_with_config",
    "hyperparameters",
    "multi_output_fit_summary",
]


def block_kernel(spec: KernelConfig, n: int) -> Any:
    r"""``ScaleKernel(RBF | Matern(nu))`` of a kernel section; hyperparameters are set from the data
    by :meth:`~flatgp_torch.ControlAffineGP.initialise_from_data`.

    ``min_lengthscale`` becomes a ``GreaterThan`` constraint of the lengthscales,
    ``max_outputscale`` an ``Interval`` constraint of the outputscale,
    :math:`\sigma^2 \in (\sigma^2_{\text{lower}}, \sigma^2_{\max})` with the library's lower bound
    :data:`~flatgp_torch.gp.defaults.OUTPUTSCALE_LOWER_BOUND`, ``outputscale_prior`` the
    ScaleKernel's ``outputscale_prior`` (:func:`_outputscale_prior`), whose log density the
    fit's objective adds (:mod:`~flatgp_torch.gp.objectives`).
    """
    import gpytorch
    from gpytorch.constraints import GreaterThan, Interval

    options: dict[str, Any] = {"ard_num_dims": n if spec.ard else None}
    if spec.min_lengthscale is not None:
        options["lengthscale_constraint"] = GreaterThan(spec.min_lengthscale)
    if spec.kind == "rbf":
        base = gpytorch.kernels.RBFKernel(**options)
    else:
        base = gpytorch.kernels.MaternKernel(nu=spec.nu, **options)
    scale: dict[str, Any] = {}
    if spec.max_outputscale is not None:
        bound = Interval(OUTPUTSCALE_LOWER_BOUND, spec.max_outputscale)
        scale["outputscale_constraint"] = bound
    if spec.outputscale_prior is not None:
        scale["outputscale_prior"] = _outputscale_prior(spec.outputscale_prior)
    return gpytorch.kernels.ScaleKernel(base, **scale)


def _outputscale_prior(spec: OutputscalePriorConfig) -> Any:
    r"""The gpytorch prior of ``spec`` on the outputscale :math:`\sigma^2`: a ``HalfNormalPrior``
    or ``HalfCauchyPrior`` of scale :math:`s` on :math:`\sigma = \sqrt{\sigma^2}` (its
    ``transform``), so its ``log_prob`` is :math:`\log p(\sigma)` of
    :class:`~flatgp_torch.config.OutputscalePriorConfig`."""
    import torch
    from gpytorch.priors import HalfCauchyPrior, HalfNormalPrior

    prior = HalfNormalPrior if spec.kind == "half_normal" else HalfCauchyPrior
    return prior(torch.tensor(spec.scale, dtype=torch.float64), transform=torch.sqrt)


def fit_forward(components: Components, data: TrainingData) -> tuple[Any, Any]:
    """The forward GP of ``data`` (exact, or sparse with ``gp.inducing_points``), fitted."""
    import torch

    from flatgp_torch.gp.means import AffineMean

    config = components.config.gp
    dtype = getattr(torch, config.dtype)
    n = components.flat_order
    train_x = torch.as_tensor(data.train_x, dtype=dtype)
    train_y = torch.as_tensor(data.train_y, dtype=dtype)
    model = _model_class(config)(
        train_x,
        train_y,
        alpha_kernel=block_kernel(config.alpha_kernel, n),
        beta_kernel=block_kernel(config.beta_kernel, n),
        mean_module=AffineMean.from_system(components.nominal) if config.nominal_mean else None,
    )
    model.initialise_from_data()
    return fit_with_config(components, model, batch_size=config.batch_size)


def _model_class(config: GpConfig) -> Callable[..., Any]:
    """``ControlAffineGP`` (``gp.inducing_points: null``) or a ``SparseControlAffineGP`` with
    ``gp.inducing_points`` inducing points, as a constructor of ``(train_x, train_y, **blocks)``."""
    if config.inducing_points is None:
        from flatgp_torch.gp.model import ControlAffineGP

        return ControlAffineGP
    from flatgp_torch.gp.sparse_model import SparseControlAffineGP

    return functools.partial(SparseControlAffineGP, num_inducing=config.inducing_points)


def fit_with_config(
    components: Components, model: Any, *, batch_size: int | None = None
) -> tuple[Any, Any]:
    """:func:`~flatgp_torch.fit_gp` of ``model`` with the config's optimiser and thread count
    (``batch_size``: the sparse model's minibatch)."""
    import torch

    from flatgp_torch.gp.fit import fit_gp

    config = components.config.gp
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        with threadpool_limits(limits=config.threads):
            return fit_gp(
                model,
                iterations=config.iterations,
                lr=config.lr,
                restarts=config.restarts,
                seed=components.config.training.seed,
                optimizer=config.optimizer,
                max_cholesky_size=config.max_cholesky_size,
                progress=sys.stderr.isatty(),
                batch_size=batch_size,
            )
    finally:
        torch.set_num_threads(previous_threads)


def fit_inverse(components: Components, data: TrainingData) -> Any:
    r"""The inverse GP of [5] on ``data``: inputs :math:`(z_i, v_i)`, targets
    :math:`\hat\psi(z_i, u_i) - v_i`, with the forward fit's optimiser settings."""
    import torch

    from flatgp_torch.gp.inverse_model import InverseGP, inverse_training_set

    inputs, targets = inverse_training_set(data.z, data.u, data.v, components.nominal)
    model = InverseGP(torch.from_numpy(inputs), torch.from_numpy(targets)).double()
    return fit_with_config(components, model)[0]


def hyperparameters(model: Any, raw_values: dict[str, Any] | None = None) -> dict[str, Any]:
    """The learned hyperparameters, constrained (actual) values, by parameter name (without a
    sparse GP's inducing points and variational distribution: they are in the posterior file);
    with ``raw_values`` (name -> raw array, e.g. a restart of ``FitRecord.restart_parameters``)
    those values under the model's constraints instead of the model's own."""
    import torch

    values = {}
    for name, raw, constraint in model.named_parameters_and_constraints():
        if name.startswith("variational_strategy."):
            continue
        if raw_values is not None:
            raw = torch.as_tensor(raw_values[name], dtype=raw.dtype)
        value = constraint.transform(raw) if constraint is not None else raw
        values[name.replace("raw_", "")] = value.detach().cpu().double().numpy().tolist()
    return values


#: Steps of a sparse fit's minibatch ELBO trace kept in the summary.
_TRACE_POINTS = 50


def fit_summary(record: Any, sparse: bool = False, model: Any = None) -> dict[str, Any]:
    """Final marginal log-likelihood per data point of every restart (a sparse GP: its ELBO per
    data point, and the best restart's minibatch ELBO trace, at most ``_TRACE_POINTS`` steps evenly
    spaced), and fit bookkeeping. With a kernel block's ``outputscale_prior`` it is the objective
    the fit maximised and the restart was chosen by, the MAP-II one: plus the log prior / N.
    With the fitted ``model`` and restarts recorded, also the hyperparameters every restart
    ended with (``restart_hyperparameters``, :func:`hyperparameters`; for
    :mod:`~flatgp_torch.pipelines.restart_ties`)."""
    fit: dict[str, Any] = {
        f"final_{'elbo' if sparse else 'mll'}_per_point": (-np.asarray(record.final_loss)).tolist(),
        "best_restart": int(record.best),
        "batch_sizes": list(record.batch_sizes),
        "optimizer": record.optimizer,
        "jitter": float(record.jitter),
        "wall_time_s": round(float(record.wall_time_s), 3),
    }
    if model is not None and record.restart_parameters:
        fit["restart_hyperparameters"] = [
            hyperparameters(model, raw) for raw in record.restart_parameters
        ]
    if sparse:
        trace = -np.asarray(record.loss_history)[record.best]
        steps = np.linspace(0, len(trace) - 1, min(_TRACE_POINTS, len(trace))).round().astype(int)
        fit["elbo_per_point_trace"] = {"step": steps.tolist(), "elbo": trace[steps].tolist()}
    return fit


def check_multi_output_gp(config: GpConfig) -> None:
    """Refuse the ``gp`` settings the batched fit of several flat outputs does not offer: it
    fits exact GPs with Adam and the default kernel blocks (``ScaleKernel(RBF(ARD))``)."""
    default = GpConfig()
    unsupported = {
        "optimizer": (config.optimizer != "adam", "set gp.optimizer: adam"),
        "inducing_points": (config.inducing_points is not None, "leave it null (exact GPs)"),
        "alpha_kernel": (config.alpha_kernel != default.alpha_kernel, "leave it out"),
        "beta_kernel": (config.beta_kernel != default.beta_kernel, "leave it out"),
        "calibrate_beta": (config.calibrate_beta, "leave it false"),
    }
    for key, (refused, fix) in unsupported.items():
        if refused:
            raise ConfigError(
                f"gp.{key}",
                f"not supported for several flat outputs (one batched Adam fit of exact GPs"
                f" with the default kernels): {fix}",
            )


def fit_multi_output_forward(components: Components, data: TrainingData) -> Any:
    """One GP per flat output of ``data`` (targets ``(N, p)``), outputs x restarts in one batch
    (:func:`~flatgp_torch.gp.multi_output.fit_multi_output`), with the config's settings."""
    import torch

    from flatgp_torch.gp.means import AffineMean
    from flatgp_torch.gp.multi_output import fit_multi_output

    config = components.config.gp
    dtype = getattr(torch, config.dtype)
    nominal = components.nominal
    means = (
        [AffineMean.from_system(nominal, output=i) for i in range(data.num_outputs)]
        if config.nominal_mean
        else None
    )
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        with threadpool_limits(limits=config.threads):
            return fit_multi_output(
                torch.as_tensor(data.train_x, dtype=dtype),
                torch.as_tensor(data.train_y, dtype=dtype),
                num_inputs=data.num_inputs,
                mean_modules=means,
                iterations=config.iterations,
                lr=config.lr,
                restarts=config.restarts,
                seed=components.config.training.seed,
                progress=sys.stderr.isatty(),
                max_cholesky_size=config.max_cholesky_size,
            )
    finally:
        torch.set_num_threads(previous_threads)


def multi_output_fit_summary(fit: Any) -> dict[str, Any]:
    """Per output: the final marginal log-likelihood per data point of every restart and the
    restart kept; the number of (output, restart) problems, of batched chunks they were trained
    in, and the wall time."""
    return {
        "final_mll_per_point": (-np.asarray(fit.final_loss)).tolist(),
        "best_restart": list(fit.best),
        "problems": int(np.asarray(fit.final_loss).size),
        "batched_chunks": len(fit.records),
        "optimizer": fit.records[0].optimizer,
        "jitter": max(float(record.jitter) for record in fit.records),
        "wall_time_s": round(sum(float(record.wall_time_s) for record in fit.records), 3),
    }
