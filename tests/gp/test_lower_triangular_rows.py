"""lower_triangular_rows: the per-row dtrmv product against numpy's dense product."""

from __future__ import annotations

import numpy as np
import pytest

from flatgp_torch.gp.variance_factor import lower_triangular_rows


@pytest.mark.parametrize("num_rows", [1, 2, 3])
def test_equals_the_dense_product_and_overwrites_the_rows(num_rows: int) -> None:
    rng = np.random.default_rng(num_rows)
    factor = np.asfortranarray(np.tril(rng.normal(size=(40, 40))))
    rows = rng.normal(size=(num_rows, 40))
    expected = rows @ factor.T  # the upper triangle of factor is zero
    result = lower_triangular_rows(factor, rows)
    assert result is rows
    np.testing.assert_allclose(rows, expected, rtol=1e-13, atol=1e-13)


def test_reads_only_the_lower_triangle_and_writes_through_a_view() -> None:
    """Garbage above the diagonal is ignored; rows of a view of a larger array are updated there."""
    rng = np.random.default_rng(7)
    lower = np.tril(rng.normal(size=(30, 30)))
    factor = np.asfortranarray(lower + np.triu(rng.normal(size=(30, 30)), 1) * 1e6)
    stacked = rng.normal(size=(2, 3, 30))
    expected = stacked[1] @ lower.T
    lower_triangular_rows(factor, stacked[1])
    np.testing.assert_allclose(stacked[1], expected, rtol=1e-13, atol=1e-12)
