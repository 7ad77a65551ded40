"""The restart batching rule."""

from __future__ import annotations

import torch

from flatgp_torch.gp.restarts import restart_batch_size

DTYPE = torch.float64


def test_restart_batch_size_rule() -> None:
    assert restart_batch_size(250, 8) == 8
    assert restart_batch_size(500, 8) == 2
    assert restart_batch_size(513, 8) == 1
    assert restart_batch_size(1000, 8) == 1
    assert restart_batch_size(100, 3) == 3
