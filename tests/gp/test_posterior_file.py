"""The posterior file format: round trip, checksum, schema and shape validation (numpy only)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import safetensors.numpy

from flatgp_torch.gp.np_kernels import StationaryKernel
from flatgp_torch.gp.posterior_file import (
    SCHEMA_VERSION,
    MeanSpec,
    PosteriorFile,
    PosteriorFileError,
    checksum,
    read_posterior_file,
    write_posterior_file,
)


def _contents(mean: MeanSpec, *, num_inputs: int = 1, num_train: int = 30) -> PosteriorFile:
    """Arbitrary but well-formed contents: any SPD matrix's factor is a valid Cholesky factor."""
    rng = np.random.default_rng(num_inputs * num_train)
    root = rng.standard_normal((num_train, num_train))
    return PosteriorFile(
        train_inputs=rng.uniform(-2, 2, (num_train, 2 + num_inputs)),
        num_inputs=num_inputs,
        weights=rng.standard_normal(num_train),
        cholesky_factor=np.linalg.cholesky(root @ root.T + num_train * np.eye(num_train)),
        prior_mean_train=rng.standard_normal(num_train),
        noise=0.01,
        alpha_kernel=StationaryKernel("rbf", np.array([0.7, 1.3]), 1.5, None),
        beta_kernels=tuple(
            StationaryKernel("matern32", np.array([0.9]), 0.5 + j, (j % 2,))
            for j in range(num_inputs)
        ),
        mean=mean,
        jitter=0.0,
        user_metadata={"run": "abc", "seed": 3},
    )


@pytest.fixture
def written(tmp_path) -> Path:
    return write_posterior_file(tmp_path / "p.safetensors", _contents(MeanSpec("zero")))


@pytest.mark.parametrize(
    ("mean", "num_inputs"),
    [
        (MeanSpec("zero"), 1),
        (MeanSpec("constant", constant=-0.25), 1),
        (MeanSpec("affine", system={"system": "pendulum", "params": {"mass": 2.0}}), 2),
        (MeanSpec("affine"), 1),
    ],
)
def test_round_trip_preserves_every_field(tmp_path, mean, num_inputs):
    contents = _contents(mean, num_inputs=num_inputs)
    read, header = read_posterior_file(write_posterior_file(tmp_path / "p.safetensors", contents))
    for name in ("train_inputs", "weights", "cholesky_factor", "prior_mean_train"):
        np.testing.assert_array_equal(getattr(read, name), getattr(contents, name))
    for name in ("num_inputs", "noise", "mean", "jitter", "user_metadata"):
        assert getattr(read, name) == getattr(contents, name)
    for got, expected in zip(
        (read.alpha_kernel, *read.beta_kernels),
        (contents.alpha_kernel, *contents.beta_kernels),
        strict=True,
    ):
        np.testing.assert_array_equal(got.lengthscale, expected.lengthscale)
        assert (got.profile, got.outputscale, got.active_dims) == (
            expected.profile,
            expected.outputscale,
            expected.active_dims,
        )
    assert (header["state_dim"], header["num_inputs"], header["num_train"]) == (2, num_inputs, 30)
    assert header["schema_version"] == SCHEMA_VERSION
    assert header["sha256"] == checksum(
        header, safetensors.numpy.load_file(tmp_path / "p.safetensors")
    )
    assert not list(tmp_path.glob(".*.tmp")), "atomic write left a temporary file"


def test_unknown_mean_kind_is_refused(written):
    _rewrite(written, lambda header: {**header, "mean": {"kind": "linear"}})
    with pytest.raises(
        PosteriorFileError,
        match=r"p\.safetensors: header\.mean\.kind: expected one of \['zero', 'constant', 'affine'\]",
    ):
        read_posterior_file(written)
    with pytest.raises(ValueError, match="unknown prior mean kind 'linear'"):
        MeanSpec("linear")


def test_non_positive_factor_diagonal_is_refused(written):
    def edit(tensors):
        factor = tensors["cholesky_factor"].copy()
        factor[4, 4] = 0.0
        return {**tensors, "cholesky_factor": factor}

    _rewrite(written, lambda h: h, edit)
    with pytest.raises(ValueError, match=r"p\.safetensors: cholesky_factor has a non-positive"):
        read_posterior_file(written)


def test_non_finite_tensor_is_refused(written):
    _rewrite(written, lambda h: h, lambda t: {**t, "weights": np.full_like(t["weights"], np.inf)})
    with pytest.raises(
        ValueError, match=r"p\.safetensors: tensor 'weights' must be finite float64"
    ):
        read_posterior_file(written)


def test_tampered_tensor_data_is_refused(written):
    data = bytearray(written.read_bytes())
    data[-20] ^= 0x01
    written.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"p\.safetensors: SHA-256 checksum mismatch"):
        read_posterior_file(written)


def test_tampered_header_is_refused(written):
    data = written.read_bytes()
    assert data.count(b'\\"jitter\\": 0.0') == 1
    written.write_bytes(data.replace(b'\\"jitter\\": 0.0', b'\\"jitter\\": 1.0'))
    with pytest.raises(ValueError, match="checksum mismatch"):
        read_posterior_file(written)


@pytest.mark.parametrize("keep", [0, 5, 40, -100, -1])
def test_truncated_file_is_refused(written, keep):
    data = written.read_bytes()
    written.write_bytes(data[:keep])
    with pytest.raises(ValueError, match=r"p\.safetensors: (truncated|corrupt|not a flatgp)"):
        read_posterior_file(written)


def _rewrite(path: Path, edit_header, edit_tensors=lambda tensors: tensors) -> None:
    """Re-save with an edited header / tensors (re-signed, so that only the edit is wrong)."""
    tensors = edit_tensors(dict(safetensors.numpy.load_file(path)))
    with open(path, "rb") as handle:
        size = int.from_bytes(handle.read(8), "little")
        header = json.loads(json.loads(handle.read(size))["__metadata__"]["flatgp_torch"])
    header = edit_header(header)
    header["sha256"] = checksum(header, tensors)
    safetensors.numpy.save_file(tensors, path, metadata={"flatgp_torch": json.dumps(header)})


def test_wrong_schema_version_is_refused(written):
    _rewrite(written, lambda header: {**header, "schema_version": SCHEMA_VERSION + 1})
    with pytest.raises(
        ValueError, match=rf"p\.safetensors: schema version {SCHEMA_VERSION + 1} is not supported"
    ):
        read_posterior_file(written)


def test_foreign_safetensors_file_is_refused(tmp_path):
    path = tmp_path / "other.safetensors"
    safetensors.numpy.save_file({"w": np.zeros(3)}, path)
    with pytest.raises(ValueError, match=r"other\.safetensors: not a flatgp_torch posterior file"):
        read_posterior_file(path)


def test_inconsistent_shapes_are_refused(written):
    _rewrite(written, lambda h: h, lambda tensors: {**tensors, "weights": tensors["weights"][:-1]})
    with pytest.raises(
        ValueError, match=r"p\.safetensors: tensor 'weights' has shape \(29,\), expected \(30,\)"
    ):
        read_posterior_file(written)


def test_inconsistent_lengthscale_is_refused(written):
    def edit(tensors):
        return {**tensors, "alpha_kernel.lengthscale": np.ones(3)}

    _rewrite(written, lambda h: h, edit)
    with pytest.raises(
        ValueError, match=r"p\.safetensors: lengthscale has 3 entries for 2 active dims"
    ):
        read_posterior_file(written)
