r"""The on-disk format of an exported posterior: a safetensors archive with a JSON header.

The archive (never pickled) holds float64 tensors

* ``train_inputs`` ``(N, n + m)``: the training inputs :math:`[z_i, u_i]`;
* ``weights`` ``(N,)``: :math:`a = (K + \sigma^2 I)^{-1} (y - m(X))`;
* ``cholesky_factor`` ``(N, N)``: the lower-triangular :math:`L`, :math:`L L^\top = K + \sigma^2 I`;
* ``prior_mean_train`` ``(N,)``: the prior mean :math:`m(X)` at the training inputs;
* ``likelihood.noise`` ``(1,)``: :math:`\sigma^2`;
* ``alpha_kernel.*``, ``beta_kernels.<j>.*``: the hyperparameters of each block kernel;
* ``mean.constant`` ``(1,)``: the value of a ``ConstantMean``, if that is the prior mean;
* ``variational_factor`` ``(M, M)``: only in a file of the sparse kind (below), :math:`R`;

and, under the safetensors metadata key ``"flatgp_torch"``, a JSON header with the schema name
and version, the writer's library version, ``state_dim`` ``n``, ``num_inputs`` ``m``,
``num_train`` ``N``, the kernel spec tree, the mean spec, the likelihood, the Cholesky jitter,
the user's metadata (``"user"``) and a SHA-256 checksum (``"sha256"``) of the rest of the header
and of every tensor. :func:`write_posterior_file` and :func:`read_posterior_file` are the only
code that knows this layout; both sides go through :class:`PosteriorFile` and the typed header
:class:`PosteriorHeader` (validated by the one schema mechanism, :mod:`flatgp_torch.schema`).
Every problem with a file is a :class:`PosteriorFileError` naming the file.

A file of :math:`p > 1` flat outputs (:mod:`~flatgp_torch.gp.multi_output_file`) holds the
tensors of output :math:`i` under ``outputs.<i>.`` and a header with ``num_outputs`` and the
list of the outputs' headers; the payload functions here (:func:`read_payload`,
:func:`write_payload`, :func:`encode_posterior`, :func:`decode_posterior`) serve both.

The header's ``posterior`` is ``"exact"`` (the default) or ``"sparse"``: a sparse variational
GP (:mod:`~flatgp_torch.gp.sparse_arrays`) stores the same tensors with the ``M`` inducing points
:math:`Z` in place of the training inputs (``num_train`` is ``M``), ``weights``
:math:`w = L^{-\top}\mu`, ``cholesky_factor`` :math:`L L^\top = K_{ZZ} + \epsilon I` with the
strategy's jitter :math:`\epsilon` recorded as the Cholesky jitter, ``prior_mean_train``
:math:`m(Z)` and the lower-triangular factor :math:`R` of the whitened variational covariance
:math:`S = R R^\top`.

A second kind, the inverse GP of [5], is written and read by
:mod:`~flatgp_torch.gp.inverse_posterior_file` through the same checksummed payload functions.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import safetensors.numpy
from numpy.typing import NDArray
from safetensors import SafetensorError

from flatgp_torch._version import __version__
from flatgp_torch.atomic import atomic_path
from flatgp_torch.gp.np_kernels import StationaryKernel
from flatgp_torch.schema import NON_EMPTY, NON_NEGATIVE, SchemaError, at_least, build, to_data

__all__ = [
    "MEAN_KINDS",
    "SCHEMA_NAME",
    "SCHEMA_VERSION",
    "MeanSpec",
    "PosteriorFile",
    "PosteriorFileError",
    "PosteriorHeader",
    "checksum",
    "decode_posterior",
    "encode_posterior",
    "read_payload",
    "read_posterior_file",
    "write_checked",
    "write_payload",
    "write_posterior_file",
]

FloatArray = NDArray[np.float64]

SCHEMA_NAME = "flatgp_torch.posterior"
SCHEMA_VERSION = 1
#: The supported prior means: ``ZeroMean``, ``ConstantMean`` and ``AffineMean``.
MEAN_KINDS = ("zero", "constant", "affine")
_VARIATIONAL_FACTOR = "variational_factor"
_HEADER_KEY = "flatgp_torch"
_MEAN_CONSTANT = "mean.constant"
_NOISE = "likelihood.noise"


class PosteriorFileError(ValueError):
    """A file that is not a readable posterior file of this version; the message names it."""


@dataclass(frozen=True)
class KernelHeader:
    """The kernel spec tree: one :class:`StationaryKernel` spec for alpha, one per beta block."""

    alpha: Mapping[str, Any]
    beta: tuple[Mapping[str, Any], ...] = field(metadata=NON_EMPTY)
    type: Literal["ControlAffineKernel"] = "ControlAffineKernel"


@dataclass(frozen=True)
class MeanHeader:
    """The prior mean: its kind, the tensor of a constant, the system spec of an affine mean."""

    kind: Literal["zero", "constant", "affine"]
    constant: str | None = None
    spec: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        if self.kind == "constant" and self.constant is None:
            raise SchemaError("constant", "a constant mean needs the name of its tensor")


@dataclass(frozen=True)
class LikelihoodHeader:
    r"""The Gaussian likelihood; ``noise`` names the tensor holding :math:`\sigma^2`."""

    noise: str
    type: Literal["GaussianLikelihood"] = "GaussianLikelihood"


@dataclass(frozen=True)
class CholeskyHeader:
    r"""The absolute jitter added to :math:`K + \sigma^2 I` before factorising it."""

    jitter: float = field(metadata=NON_NEGATIVE)


@dataclass(frozen=True)
class PosteriorHeader:
    """The JSON header of a posterior file (key ``"flatgp_torch"`` of the safetensors metadata).

    ``sha256`` covers every other header field and every tensor (:func:`checksum`).
    """

    schema: str
    schema_version: int
    library_version: str
    state_dim: int = field(metadata=at_least(1))
    num_inputs: int = field(metadata=at_least(1))
    num_train: int = field(metadata=at_least(1))
    kernel: KernelHeader
    mean: MeanHeader
    likelihood: LikelihoodHeader
    cholesky: CholeskyHeader
    user: Mapping[str, Any]
    posterior: Literal["exact", "sparse"] = "exact"
    sha256: str = ""


@dataclass(frozen=True)
class MeanSpec:
    """The prior mean of an exported model, as far as the file describes it.

    Attributes:
        kind: one of :data:`MEAN_KINDS`.
        constant: the ``ConstantMean``'s value (0 for the other kinds).
        system: for ``"affine"``, the ``{"system": name, "params": {...}}`` spec that
            :func:`flatgp_torch.systems.make_system` rebuilds the mean from, or ``None``.
    """

    kind: str
    constant: float = 0.0
    system: Mapping[str, Any] | None = None

    def __post_init__(self) -> None:
        if self.kind not in MEAN_KINDS:
            raise ValueError(f"unknown prior mean kind {self.kind!r}")


@dataclass(frozen=True)
class PosteriorFile:
    r"""Everything a posterior file holds besides the checksum and the writer's library version.

    Attributes:
        train_inputs: ``(N, n + m)`` :math:`[z_i, u_i]`; the last ``num_inputs`` columns are ``u``.
        num_inputs: ``m``.
        weights: ``(N,)`` :math:`a = (K + \sigma^2 I)^{-1} (y - m(X))`.
        cholesky_factor: ``(N, N)`` lower-triangular :math:`L`, :math:`L L^\top = K + \sigma^2 I`.
        prior_mean_train: ``(N,)`` :math:`m(X)`.
        noise: :math:`\sigma^2`.
        alpha_kernel: :math:`k_\alpha`.
        beta_kernels: one :math:`k_\beta` shared by all inputs, or one per input.
        mean: the prior mean.
        jitter: the absolute jitter added to :math:`K + \sigma^2 I` before factorising it.
        user_metadata: the user's JSON-serialisable metadata.
        variational_factor: ``None`` for an exact posterior; for a sparse one ``(M, M)``
            lower-triangular :math:`R`, :math:`S = R R^\top` (the other fields as in the module
            docstring: inducing points, :math:`w`, the factor of :math:`K_{ZZ} + \epsilon I`,
            :math:`m(Z)`, :math:`\epsilon`).
    """

    train_inputs: FloatArray
    num_inputs: int
    weights: FloatArray
    cholesky_factor: FloatArray
    prior_mean_train: FloatArray
    noise: float
    alpha_kernel: StationaryKernel
    beta_kernels: tuple[StationaryKernel, ...]
    mean: MeanSpec
    jitter: float
    user_metadata: Mapping[str, Any]
    variational_factor: FloatArray | None = None

    @property
    def state_dim(self) -> int:
        """``n``."""
        return self.train_inputs.shape[1] - self.num_inputs

    @property
    def num_train(self) -> int:
        """``N``."""
        return self.train_inputs.shape[0]


def checksum(header: Mapping[str, Any], tensors: Mapping[str, FloatArray]) -> str:
    """SHA-256 of the header (without its checksum) and every tensor's name, dtype, shape, bytes."""
    digest = hashlib.sha256()
    body = {key: value for key, value in header.items() if key != "sha256"}
    digest.update(json.dumps(body, sort_keys=True).encode())
    for name in sorted(tensors):
        array = np.ascontiguousarray(tensors[name])
        digest.update(json.dumps([name, array.dtype.str, list(array.shape)]).encode())
        digest.update(array.tobytes())
    return digest.hexdigest()


def write_posterior_file(path: str | os.PathLike[str], contents: PosteriorFile) -> Path:
    """Write ``contents`` to ``path`` atomically (temporary file, fsync, rename); return the path."""
    data, tensors = encode_posterior(contents)
    data["sha256"] = checksum(data, tensors)
    write_payload(path, data, tensors)
    return Path(path)


def write_payload(
    path: str | os.PathLike[str], header: Mapping[str, Any], tensors: Mapping[str, FloatArray]
) -> None:
    """Write ``tensors`` with the JSON ``header`` atomically (temporary file, fsync, rename)."""
    with atomic_path(path) as tmp:
        safetensors.numpy.save_file(dict(tensors), tmp, metadata={_HEADER_KEY: json.dumps(header)})


def encode_posterior(contents: PosteriorFile) -> tuple[dict[str, Any], dict[str, FloatArray]]:
    """The header data (without its checksum) and the tensors of ``contents``."""
    tensors = {
        "train_inputs": contents.train_inputs,
        "weights": contents.weights,
        "cholesky_factor": contents.cholesky_factor,
        "prior_mean_train": contents.prior_mean_train,
        _NOISE: np.array([contents.noise]),
    }
    if contents.variational_factor is not None:
        tensors[_VARIATIONAL_FACTOR] = contents.variational_factor
    kind = contents.mean.kind
    if kind == "constant":
        tensors[_MEAN_CONSTANT] = np.array([contents.mean.constant])
    mean = MeanHeader(
        kind,
        constant=_MEAN_CONSTANT if kind == "constant" else None,
        spec=contents.mean.system if kind == "affine" else None,
    )
    beta_specs = []
    for j, beta in enumerate(contents.beta_kernels):
        beta_spec, beta_tensors = beta.to_spec(f"beta_kernels.{j}")
        beta_specs.append(beta_spec)
        tensors.update(beta_tensors)
    alpha_spec, alpha_tensors = contents.alpha_kernel.to_spec("alpha_kernel")
    tensors.update(alpha_tensors)
    tensors = {
        name: np.ascontiguousarray(value, dtype=np.float64) for name, value in tensors.items()
    }
    header = PosteriorHeader(
        schema=SCHEMA_NAME,
        schema_version=SCHEMA_VERSION,
        library_version=__version__,
        state_dim=contents.state_dim,
        num_inputs=contents.num_inputs,
        num_train=contents.num_train,
        kernel=KernelHeader(alpha=alpha_spec, beta=tuple(beta_specs)),
        mean=mean,
        likelihood=LikelihoodHeader(noise=_NOISE),
        cholesky=CholeskyHeader(jitter=contents.jitter),
        user=dict(contents.user_metadata),
        posterior="exact" if contents.variational_factor is None else "sparse",
    )
    return to_data(header), tensors


def write_checked(
    path: str | os.PathLike[str], header: Any, tensors: Mapping[str, FloatArray]
) -> Path:
    """Write ``tensors`` with the checksummed JSON ``header`` atomically; return the path."""
    data = to_data(header)
    data["sha256"] = checksum(data, tensors)
    write_payload(path, data, tensors)
    return Path(path)


def read_posterior_file(path: str | os.PathLike[str]) -> tuple[PosteriorFile, dict[str, Any]]:
    """Read and validate a file written by :func:`write_posterior_file` (numpy only).

    :returns: the contents and the complete JSON header.
    :raises ValueError: naming the file, if it is truncated, not a posterior file, of another
        schema version, fails its SHA-256 checksum, or has inconsistent shapes or specs.
    """
    file = Path(path)
    raw, tensors = read_payload(file)
    if raw.get("num_outputs", 1) != 1:
        raise PosteriorFileError(
            f"{file}: holds {raw['num_outputs']} flat outputs; load it with "
            "flatgp_torch.gp.multi_output_posterior.load_posterior"
        )
    try:
        return decode_posterior(raw, tensors), raw
    except (KeyError, TypeError, ValueError) as error:
        raise PosteriorFileError(f"{file}: {error}") from None


def read_payload(
    path: str | os.PathLike[str], schema: str = SCHEMA_NAME
) -> tuple[dict[str, Any], dict[str, FloatArray]]:
    """The JSON header (schema name ``schema`` and version checked) and the tensors of a
    posterior file, after its SHA-256 checksum is verified; raises :class:`PosteriorFileError`
    naming the file."""
    file = Path(path)
    data = file.read_bytes()
    raw = _read_header(data, file, schema)
    try:
        tensors = safetensors.numpy.load(data)
    except SafetensorError as error:
        raise PosteriorFileError(f"{file}: corrupt safetensors data ({error})") from None
    if checksum(raw, tensors) != raw.get("sha256"):
        raise PosteriorFileError(
            f"{file}: SHA-256 checksum mismatch, the file was modified or corrupted"
        )
    return raw, tensors


def decode_posterior(raw: Mapping[str, Any], tensors: Mapping[str, FloatArray]) -> PosteriorFile:
    """The contents described by the header data ``raw`` (validated as a :class:`PosteriorHeader`)."""
    return _contents(build(PosteriorHeader, raw, "header"), tensors)


def _read_header(data: bytes, file: Path, schema: str) -> dict[str, Any]:
    """The flatgp_torch JSON header of safetensors ``data``, with its schema name (``schema``)
    and version checked (the rest is checked by the schema's header dataclass)."""
    size = int.from_bytes(data[:8], "little") if len(data) >= 8 else -1
    if size < 0 or 8 + size > len(data):
        raise PosteriorFileError(
            f"{file}: truncated file ({len(data)} bytes), no complete safetensors header"
        )
    try:
        header = json.loads(json.loads(data[8 : 8 + size])["__metadata__"][_HEADER_KEY])
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError):
        raise PosteriorFileError(
            f"{file}: not a flatgp_torch posterior file (no {_HEADER_KEY!r} header)"
        ) from None
    if not isinstance(header, dict) or header.get("schema") != schema:
        raise PosteriorFileError(
            f"{file}: not a flatgp_torch posterior file (schema is not {schema!r})"
        )
    if header.get("schema_version") != SCHEMA_VERSION:
        raise PosteriorFileError(
            f"{file}: schema version {header.get('schema_version')!r} is not supported "
            f"(this library reads version {SCHEMA_VERSION})"
        )
    return header


def _contents(header: PosteriorHeader, tensors: Mapping[str, FloatArray]) -> PosteriorFile:
    """Check the tensors against the typed header (shapes, finite float64, specs), parse them."""
    state_dim, num_inputs, num_train = header.state_dim, header.num_inputs, header.num_train
    expected = {
        "train_inputs": (num_train, state_dim + num_inputs),
        "weights": (num_train,),
        "cholesky_factor": (num_train, num_train),
        "prior_mean_train": (num_train,),
    }
    if header.posterior == "sparse":
        expected[_VARIATIONAL_FACTOR] = (num_train, num_train)
    elif _VARIATIONAL_FACTOR in tensors:
        raise ValueError(f"tensor {_VARIATIONAL_FACTOR!r} in a file of the exact kind")
    for name, shape in expected.items():
        if tensors[name].shape != shape:
            raise ValueError(f"tensor {name!r} has shape {tensors[name].shape}, expected {shape}")
    for name, tensor in tensors.items():
        if tensor.dtype != np.float64 or not np.all(np.isfinite(tensor)):
            raise ValueError(f"tensor {name!r} must be finite float64")
    factor = tensors["cholesky_factor"]
    if not np.all(np.diagonal(factor) > 0):
        raise ValueError("cholesky_factor has a non-positive diagonal")
    alpha_kernel = StationaryKernel.from_spec(header.kernel.alpha, tensors)
    beta_kernels = tuple(StationaryKernel.from_spec(spec, tensors) for spec in header.kernel.beta)
    if len(beta_kernels) not in (1, num_inputs):
        raise ValueError(f"{len(beta_kernels)} beta kernels for num_inputs={num_inputs}")
    for block in [alpha_kernel, *beta_kernels]:
        block.check_state_dim(state_dim)
    mean_header = header.mean
    mean = MeanSpec(
        mean_header.kind,
        constant=_scalar(tensors, mean_header.constant) if mean_header.constant else 0.0,
        system=to_data(mean_header.spec) if mean_header.kind == "affine" else None,
    )
    return PosteriorFile(
        train_inputs=tensors["train_inputs"],
        num_inputs=num_inputs,
        weights=tensors["weights"],
        cholesky_factor=factor,
        prior_mean_train=tensors["prior_mean_train"],
        noise=_scalar(tensors, header.likelihood.noise),
        alpha_kernel=alpha_kernel,
        beta_kernels=beta_kernels,
        mean=mean,
        jitter=header.cholesky.jitter,
        user_metadata=to_data(header.user),
        variational_factor=tensors.get(_VARIATIONAL_FACTOR),
    )


def _scalar(tensors: Mapping[str, FloatArray], name: str) -> float:
    """The one value of tensor ``name``."""
    return float(tensors[name].reshape(()))
