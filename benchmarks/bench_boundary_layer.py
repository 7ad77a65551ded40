r"""Total variation of the robust LQR's input with and without a boundary layer.

Both robust LQRs (``robust_lqr``, the inverse GP of [5], and ``robust_lqr_exact``) command
:math:`v_{rob} = -c\,\mathrm{sign}(w)`, a sliding-mode term that switches at the control rate.
With ``boundary_layer`` :math:`\varepsilon > 0` it becomes :math:`-c\,\mathrm{clip}(w/\varepsilon,
-1, 1)`. For the models of a training run this script runs each controller on the true plant with
true-state feedback over the configured evaluation references (no input bounds) and prints, per
:math:`\varepsilon`, the input's total variation :math:`\mathrm{TV}(u) = \sum_k |u_{k+1} - u_k|`
and the mean tracking error, averaged over the references.

Usage::

    python benchmarks/bench_boundary_layer.py RUN_DIR [--eps 0 0.01 0.1 1] [--targets exact]

``RUN_DIR`` is a training run (its first training seed's models) or one of its ``seed-<s>/``
directories (that seed's models; the config is the run's).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from flatgp_torch.config import load_config
from flatgp_torch.control.controllers import make_controller
from flatgp_torch.gp.posterior import load_posterior
from flatgp_torch.pipelines.components import build_components, reference_from_config
from flatgp_torch.pipelines.run_posteriors import load_inverse_posterior
from flatgp_torch.rundir import SUMMARY_FILE
from flatgp_torch.simulation import simulate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path, help="a training run or seed directory")
    parser.add_argument("--eps", type=float, nargs="+", default=[0.0, 0.01, 0.1, 1.0])
    parser.add_argument("--targets", default="exact", help="training targets of the models")
    args = parser.parse_args()
    config_file = args.run / "config.yaml"
    config = load_config(config_file if config_file.is_file() else args.run.parent / "config.yaml")
    components = build_components(config)
    files = json.loads((args.run / SUMMARY_FILE).read_text())["posteriors"][args.targets]
    models = {
        "robust_lqr": load_inverse_posterior(args.run / files["inverse"])[0],
        "robust_lqr_exact": load_posterior(args.run / files["forward"]),
    }
    evaluation = config.evaluation
    references = [
        reference_from_config(spec, "evaluation.scenarios")
        for scenario in evaluation.scenarios
        for spec in scenario.references()
    ]
    print(f"{args.run} ({args.targets} targets), {len(references)} references, true state")
    print(f"{'controller':<18} {'eps':>6} {'TV(u) [rad]':>12} {'mean |e|':>10}")
    with threadpool_limits(limits=1):
        for name, model in models.items():
            for eps in args.eps:
                variation, error = [], []
                for reference in references:
                    controller = make_controller(
                        name,
                        clf=components.clf,
                        nominal=components.nominal,
                        posterior=model,
                        boundary_layer=eps,
                    )
                    rollout = simulate(
                        components.plant,
                        controller,
                        reference,
                        duration=evaluation.duration,
                        control_dt=evaluation.control_dt,
                        sim_dt=evaluation.sim_dt,
                    )
                    variation.append(float(np.sum(np.abs(np.diff(rollout.u)))))
                    error.append(float(np.mean(np.abs(rollout.z_true[:, 0] - rollout.z_ref[:, 0]))))
                print(f"{name:<18} {eps:>6g} {np.mean(variation):>12.4g} {np.mean(error):>10.4g}")


if __name__ == "__main__":
    main()
