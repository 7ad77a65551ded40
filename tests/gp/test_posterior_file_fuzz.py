"""Fuzz of the posterior file loader: a damaged file is refused with the file-format error, never
another exception.

Three kinds of damage: truncation at any length, one flipped bit anywhere, and a re-signed
header (valid checksum) with one value replaced by arbitrary JSON, which reaches the header
schema and the shape checks behind the checksum.
"""

from __future__ import annotations

import functools
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import safetensors.numpy
from hypothesis import given, settings
from hypothesis import strategies as st

from flatgp_torch.gp.np_kernels import StationaryKernel
from flatgp_torch.gp.posterior import load_posterior
from flatgp_torch.gp.posterior_file import (
    MeanSpec,
    PosteriorFile,
    PosteriorFileError,
    checksum,
    read_posterior_file,
    write_posterior_file,
)
from tests.helpers.budget import examples

NUM_TRAIN = 6


@functools.cache
def _valid_file() -> bytes:
    """The bytes of a small well-formed posterior file (constant mean, two inputs)."""
    rng = np.random.default_rng(0)
    root = rng.standard_normal((NUM_TRAIN, NUM_TRAIN))
    contents = PosteriorFile(
        train_inputs=rng.uniform(-1, 1, (NUM_TRAIN, 4)),
        num_inputs=2,
        weights=rng.standard_normal(NUM_TRAIN),
        cholesky_factor=np.linalg.cholesky(root @ root.T + NUM_TRAIN * np.eye(NUM_TRAIN)),
        prior_mean_train=np.full(NUM_TRAIN, 0.5),
        noise=0.01,
        alpha_kernel=StationaryKernel("rbf", np.array([0.7, 1.3]), 1.5, None),
        beta_kernels=(StationaryKernel("matern52", np.array([0.9]), 0.5, (1,)),),
        mean=MeanSpec("constant", constant=0.5),
        jitter=0.0,
        user_metadata={"run": "fuzz"},
    )
    with tempfile.TemporaryDirectory() as directory:
        return write_posterior_file(Path(directory) / "p.safetensors", contents).read_bytes()


def _assert_refused_or_read(data: bytes) -> None:
    """Read ``data`` with the file reader and the loader: success or the file-format error."""
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory) / "p.safetensors"
        path.write_bytes(data)
        try:
            read_posterior_file(path)
        except PosteriorFileError as error:
            assert str(error).startswith(str(path)) and "\n" not in str(error)
            return
        try:
            load_posterior(path)
        except ValueError as error:
            assert "\n" not in str(error)


def test_the_unmodified_file_loads() -> None:
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory) / "p.safetensors"
        path.write_bytes(_valid_file())
        assert load_posterior(path) is not None


@settings(max_examples=examples(200), deadline=None)
@given(fraction=st.floats(0.0, 1.0, exclude_max=True))
def test_truncated_files_are_refused(fraction: float) -> None:
    data = _valid_file()
    truncated = data[: int(fraction * len(data))]
    with tempfile.TemporaryDirectory() as directory:
        path = Path(directory) / "p.safetensors"
        path.write_bytes(truncated)
        try:
            read_posterior_file(path)
        except PosteriorFileError:
            return
    raise AssertionError(f"a file truncated to {len(truncated)} bytes was read")


@settings(max_examples=examples(300), deadline=None)
@given(position=st.floats(0.0, 1.0, exclude_max=True), bit=st.integers(0, 7))
def test_bit_flipped_files_are_refused_or_unchanged(position: float, bit: int) -> None:
    data = bytearray(_valid_file())
    data[int(position * len(data))] ^= 1 << bit
    _assert_refused_or_read(bytes(data))


JSON = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=False)
    | st.text(max_size=12),
    lambda children: (
        st.lists(children, max_size=3) | st.dictionaries(st.text(max_size=8), children, max_size=3)
    ),
    max_leaves=6,
)


def _leaf_paths(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every path to a value of a JSON tree (including the inner nodes), root excluded."""
    if isinstance(value, dict):
        children = list(value.items())
    elif isinstance(value, list):
        children = list(enumerate(value))
    else:
        return []
    paths = []
    for key, child in children:
        paths.append((*prefix, key))
        paths.extend(_leaf_paths(child, (*prefix, key)))
    return paths


@settings(max_examples=examples(300), deadline=None)
@given(data=st.data(), replacement=JSON)
def test_resigned_header_with_any_value_replaced_is_refused_or_read(
    data: st.DataObject, replacement: Any
) -> None:
    raw = _valid_file()
    size = int.from_bytes(raw[:8], "little")
    header = json.loads(json.loads(raw[8 : 8 + size])["__metadata__"]["flatgp_torch"])
    paths = [p for p in _leaf_paths(header) if p[0] not in ("schema", "schema_version", "sha256")]
    path = data.draw(st.sampled_from(paths))
    node = header
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = replacement
    tensors = safetensors.numpy.load(raw)
    header["sha256"] = checksum(header, tensors)
    signed = safetensors.numpy.save(tensors, metadata={"flatgp_torch": json.dumps(header)})
    _assert_refused_or_read(signed)
