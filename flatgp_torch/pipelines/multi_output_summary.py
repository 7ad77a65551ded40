r"""The training summary of a plant with :math:`p > 1` flat outputs (numpy only).

The posterior file of such a run holds one GP per flat output
(:func:`~flatgp_torch.pipelines.gp_fits.fit_multi_output_forward`). Each output :math:`i` is
checked on its own against the plant's true flat input :math:`v_i = \psi_i(z, u)`, on the same
two sample sets as a single-output posterior (the held-out block of the training run and the
nominal LQR on the first evaluation reference), with the RMSE of :math:`\mu_i`, that of the
nominal model :math:`\hat\psi_i` and the coverage of :math:`\mu_i \pm \beta^{1/2}\sigma_i`
(:class:`~flatgp_torch.pipelines.posterior_check.PosteriorCheck`). The check's top-level entries
pool the outputs: RMSE over all :math:`(i, t)`, coverage the share of all covered
:math:`(i, t)`; ``outputs`` lists the per-output ones.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from flatgp_torch.data import TrainingData
from flatgp_torch.figures import BandPanel, Line, band_panels, line_plot
from flatgp_torch.pipelines.components import Components
from flatgp_torch.pipelines.posterior_check import PosteriorCheck
from flatgp_torch.report.calibration import calibration

__all__ = ["OUTPUT_NAMES", "check_outputs", "output_name", "pooled_check", "training_figures"]

#: The names of the planar flat outputs in summaries, figures and reports (others: ``y<i>``).
OUTPUT_NAMES = {"planar_quadrotor": ("x", "z"), "two_link_arm": ("q1", "q2")}


def output_name(system: str, index: int) -> str:
    """The name of flat output ``index`` of ``system`` (``x``, ``z`` for the planar quadrotor)."""
    names = OUTPUT_NAMES.get(system, ())
    return names[index] if index < len(names) else f"y{index + 1}"


def check_outputs(
    components: Components,
    posterior: Any,
    samples: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
    beta_half: float,
) -> dict[str, tuple[PosteriorCheck, ...]]:
    """Per sample set ``name -> (t, z, u, v)``, one :class:`PosteriorCheck` per flat output."""
    return {
        name: PosteriorCheck.per_output(posterior, components.nominal, *arrays, beta_half)
        for name, arrays in samples.items()
    }


def pooled_check(checks: Sequence[PosteriorCheck], names: Sequence[str]) -> dict[str, Any]:
    """The summary of one sample set: pooled over the outputs, and ``outputs`` one by one."""
    mean = np.concatenate([check.mean for check in checks])
    sigma = np.concatenate([check.sigma for check in checks])
    truth = np.concatenate([check.v_true for check in checks])
    nominal = np.concatenate([check.nominal for check in checks])
    beta_half = checks[0].beta_half
    return {
        "num_points": int(checks[0].t.size),
        "t_start_s": float(checks[0].t[0]),
        "t_end_s": float(checks[0].t[-1]),
        "rmse": float(np.sqrt(np.mean((mean - truth) ** 2))),
        "nominal_rmse": float(np.sqrt(np.mean((nominal - truth) ** 2))),
        "coverage": float(np.mean(np.abs(mean - truth) <= beta_half * sigma)),
        "calibration": calibration(mean, sigma, truth).to_data(),
        "outputs": {name: check.summary() for name, check in zip(names, checks, strict=True)},
    }


def training_figures(
    run: Any,
    data: TrainingData,
    checks: Mapping[str, Sequence[PosteriorCheck]],
    names: Sequence[str],
    titles: Mapping[str, str],
) -> None:
    """Per flat output: the training targets against the truth, and the GP mean with its
    :math:`\\beta^{1/2}\\sigma` band on each sample set (``figures/gp_fit_<name>.png``)."""
    colors = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:olive")
    lines = [
        Line(f"v_{name} target", data.t, data.v[:, i], colors[i % len(colors)])
        for i, name in enumerate(names)
    ]
    lines += [
        Line(f"u{j + 1}", data.t, data.u[:, j], colors[(len(names) + j) % len(colors)])
        for j in range(data.num_inputs)
    ]
    line_plot(
        run.file("figures/training_data.png"),
        lines=lines,
        ylabel="flat inputs v, inputs u",
        title="Training run: targets of each flat output and the applied inputs",
    )
    for i, name in enumerate(names):
        panels = [
            BandPanel(
                title=f"GP posterior of v_{name}: {titles[key]}",
                t=found[i].t,
                mean=found[i].mean,
                band=found[i].beta_half * found[i].sigma,
                nominal=found[i].nominal,
                truth=found[i].v_true,
                band_label=f"mean +- {found[i].beta_half:g} sigma",
            )
            for key, found in checks.items()
        ]
        band_panels(
            run.file(f"figures/gp_fit_{name}.png"), panels, ylabel=f"v_{name}, truth psi(z, u)"
        )
