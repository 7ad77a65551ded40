"""Rollout batches: every cell once, groups kept apart, the same controller mix in every batch,
and a rollout's result independent of the batch it runs in."""

from __future__ import annotations

from collections import Counter

import numpy as np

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


def test_a_rollout_gives_the_same_row_alone_and_in_a_batch(tmp_path) -> None:
    from flatgp_torch.cli import train_main
    from flatgp_torch.pipelines.evaluate import prepare_evaluation
    from flatgp_torch.pipelines.rollout_tasks import PanelFiles, TaskContext, config_json, run_batch

    overrides = ["--set", f"output.runs_root={tmp_path}"]
    assert train_main(["configs/quick.yaml", *overrides, "--out", str(tmp_path / "t")]) == 0
    config = load_config("configs/quick.yaml")
    setup = prepare_evaluation(config, tmp_path / "t" / "posterior.safetensors")
    context = TaskContext(
        configs={key: config_json(variant) for key, variant in setup.configs.items()},
        panels={
            (seed, feedback): PanelFiles.of(setup.models(seed, feedback))
            for seed in setup.posteriors
            for feedback in config.evaluation.state_feedback
        },
    )
    specs = [s for s in rollout_specs(config, tuple(setup.posteriors)) if s.state_feedback == "ekf"]
    together = run_batch(context, specs[:3])
    for spec, outcome in zip(specs[:3], together, strict=True):
        (alone,) = run_batch(context, [spec])
        for key, value in alone.row.items():
            if not key.startswith("step_time"):
                assert np.array_equal(value, outcome.row[key]) or value == outcome.row[key], key
