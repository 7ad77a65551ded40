"""Rollout batches: every cell once, groups kept apart, the same controller mix in every batch,
and a rollout's result independent of the batch it runs in."""

from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np
import pytest

from flatgp_torch.config import load_config
from flatgp_torch.pipelines.evaluate import rollout_specs
from flatgp_torch.pipelines.rollout_tasks import BATCH_SIZE, batches


def _paper_specs():
    config = load_config("configs/quadrotor_1d.yaml")
    return config, list(rollout_specs(config, training_seeds=(0, 1)))


def test_every_spec_runs_once_in_a_batch_of_its_own_group() -> None:
    _, specs = _paper_specs()
    grouped = list(batches(specs))
    flat = [spec for batch in grouped for spec in batch]
    assert sorted(map(repr, flat)) == sorted(map(repr, specs))
    for batch in grouped:
        assert 0 < len(batch) <= BATCH_SIZE
        assert len({(s.point, s.training_seed, s.state_feedback) for s in batch}) == 1


def test_the_batches_of_a_group_hold_the_same_controller_mix() -> None:
    config, specs = _paper_specs()
    by_group: dict[tuple, list[Counter]] = {}
    for batch in batches(specs):
        key = (batch[0].point, batch[0].training_seed, batch[0].state_feedback)
        by_group.setdefault(key, []).append(Counter(s.controller_index for s in batch))
    assert any(len(counts) > 1 for counts in by_group.values())
    for counts in by_group.values():
        for index in range(len(config.controllers)):
            per_batch = [count[index] for count in counts]
            assert max(per_batch) - min(per_batch) <= 1, (index, per_batch)
        sizes = [sum(count.values()) for count in counts]
        assert max(sizes) - min(sizes) <= 1


@pytest.fixture(scope="module")
def quick_context(tmp_path_factory):
    """The quick config trained once, and the task context of its evaluation."""
    from flatgp_torch.cli import train_main
    from flatgp_torch.pipelines.evaluate import prepare_evaluation
    from flatgp_torch.pipelines.rollout_tasks import PanelFiles, TaskContext, config_json

    root = tmp_path_factory.mktemp("quick")
    overrides = ["--set", f"output.runs_root={root}"]
    assert train_main(["configs/quick.yaml", *overrides, "--out", str(root / "t")]) == 0
    config = load_config("configs/quick.yaml")
    setup = prepare_evaluation(config, root / "t" / "posterior.safetensors")
    context = TaskContext(
        configs={key: config_json(variant) for key, variant in setup.configs.items()},
        panels={
            (seed, feedback): PanelFiles.of(setup.models(seed, feedback))
            for seed in setup.posteriors
            for feedback in config.evaluation.state_feedback
        },
    )
    return config, setup, context


@pytest.mark.parametrize("timed", [True, False], ids=["timed", "shared queries"])
def test_a_rollout_gives_the_same_row_alone_and_in_a_batch(quick_context, timed) -> None:
    from flatgp_torch.pipelines.rollout_tasks import run_batch

    config, setup, context = quick_context
    specs = [
        dataclasses.replace(s, timed=timed)
        for s in rollout_specs(config, tuple(setup.posteriors))
        if s.state_feedback == "ekf"
    ]
    together = run_batch(context, specs[:3])
    for spec, outcome in zip(specs[:3], together, strict=True):
        (alone,) = run_batch(context, [spec])
        for key, value in alone.row.items():
            if not key.startswith("step_time"):
                assert np.array_equal(value, outcome.row[key]) or value == outcome.row[key], key


def test_first_seeds_times_the_first_training_seed_and_noise_seed_of_each_entry() -> None:
    config = load_config("configs/quadrotor_1d.yaml")
    assert config.evaluation.timed_rollouts == "first_seeds"
    specs = list(rollout_specs(config, training_seeds=(3, 1, 2)))
    for spec in specs:
        entry = config.controllers[spec.controller_index]
        first_seed = (entry.seeds or config.evaluation.seeds)[0]
        assert spec.timed == (spec.training_seed == 3 and spec.seed == first_seed), spec
    timed = Counter(s.controller_index for s in specs if s.timed)
    assert set(timed.values()) == {16}  # 2 bounds x 4 omegas x (EKF seed 0, true state)
    every = dataclasses.replace(config.evaluation, timed_rollouts="all")
    config_all = dataclasses.replace(config, evaluation=every)
    assert all(s.timed for s in rollout_specs(config_all, training_seeds=(3, 1)))


def test_untimed_rollouts_decide_as_timed_ones_and_record_no_time(
    quick_context, monkeypatch
) -> None:
    """Untimed rollouts share one batched query per step: every non-timing field of their rows
    equals the timed rows' to rounding, and their step times are None."""
    from flatgp_torch.pipelines import shared_queries
    from flatgp_torch.pipelines.rollout_tasks import run_batch

    batched: list[int] = []
    prepare = shared_queries.SharedQueries.prepare

    def counting_prepare(self, z_hat):
        prepare(self, z_hat)
        batched.append(len(self._prepared))

    monkeypatch.setattr(shared_queries.SharedQueries, "prepare", counting_prepare)

    config, setup, context = quick_context
    specs = [
        dataclasses.replace(spec, timed=True)
        for spec in rollout_specs(config, tuple(setup.posteriors))
        if spec.state_feedback == "ekf" and spec.bounds is not None
    ]
    assert {config.controllers[s.controller_index].name for s in specs} >= {"socp", "closed_form"}
    timed = run_batch(context, specs)
    assert batched == []  # timed rollouts query the posterior themselves
    untimed = run_batch(context, [dataclasses.replace(spec, timed=False) for spec in specs])
    readers = sum(config.controllers[s.controller_index].name != "nominal_lqr" for s in specs)
    readers -= sum(config.controllers[s.controller_index].name == "robust_lqr" for s in specs)
    assert batched and max(batched[1:]) == readers  # one batch for every forward-GP reader
    for a, b in zip(timed, untimed, strict=True):
        for key, value in a.row.items():
            if key.startswith("step_time"):
                assert value > 0.0 and b.row[key] is None, key
            elif isinstance(value, float):
                assert b.row[key] == pytest.approx(value, rel=1e-7, abs=1e-12), key
            else:
                assert b.row[key] == value, key
        np.testing.assert_allclose(b.trace.u, a.trace.u, rtol=0, atol=1e-8)


def test_the_robust_lqr_gets_a_bound_check_and_the_others_none(quick_context) -> None:
    from flatgp_torch.control.robust_settings import DEFAULT_DELTA
    from flatgp_torch.pipelines.rollout_tasks import run_batch

    config, setup, context = quick_context
    first = {}  # the first spec of each controller entry
    for spec in rollout_specs(config, tuple(setup.posteriors)):
        first.setdefault(spec.controller_index, spec)
    specs = list(first.values())
    names = [config.controllers[s.controller_index].name for s in specs]
    assert "robust_lqr" in names and len(set(names)) > 1
    for name, outcome in zip(names, run_batch(context, specs), strict=True):
        if name != "robust_lqr":
            assert outcome.bound is None, name
            continue
        check = outcome.bound
        assert check.probability == pytest.approx(np.sqrt(1 - DEFAULT_DELTA))
        assert 0.0 <= check.coverage <= 1.0 and 0.0 <= check.at_cap <= 1.0
