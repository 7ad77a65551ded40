from pathlib import Path

import pytest

from flatgp_torch.atomic import atomic_path, atomic_write_text


def test_write_replaces_and_leaves_no_temp(tmp_path: Path) -> None:
    target = tmp_path / "sub" / "out.txt"
    atomic_write_text(target, "first")
    atomic_write_text(target, "second")
    assert target.read_text() == "second"
    assert sorted(p.name for p in target.parent.iterdir()) == ["out.txt"]


def test_failed_writer_keeps_previous_file(tmp_path: Path) -> None:
    target = tmp_path / "out.txt"
    atomic_write_text(target, "previous")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    assert target.read_text() == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.txt"]


def test_result_files_get_ordinary_permissions(tmp_path: Path) -> None:
    import os

    mask = os.umask(0o022)
    try:
        target = atomic_write_text(tmp_path / "out.txt", "x")
    finally:
        os.umask(mask)
    assert target.stat().st_mode & 0o777 == 0o644


def test_writer_that_recreates_the_file_still_gets_ordinary_permissions(tmp_path: Path) -> None:
    """safetensors' save_file re-creates its target 0600: the final file must still be 0644."""
    import os

    import numpy as np
    import safetensors.numpy

    mask = os.umask(0o022)
    try:
        with atomic_path(tmp_path / "posterior.safetensors") as tmp:
            safetensors.numpy.save_file({"a": np.zeros(3)}, tmp)
    finally:
        os.umask(mask)
    assert (tmp_path / "posterior.safetensors").stat().st_mode & 0o777 == 0o644
