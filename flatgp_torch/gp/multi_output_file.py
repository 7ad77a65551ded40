r"""The file format of the posterior of :math:`p > 1` flat outputs: one file, one section each.

A system with flat outputs :math:`y_1, \dots, y_p` has one control-affine GP per output
(:mod:`~flatgp_torch.gp.multi_output`), each with its own hyperparameters and targets. Their
posteriors go into ONE safetensors file (never pickled): output :math:`i` is a complete
single-output section, its tensors named ``outputs.<i>.<name>`` (the names of
:mod:`~flatgp_torch.gp.posterior_file`) and its header, a single-output file's with the
checksum of that section, the entry ``i`` of the header's ``outputs`` list. The header (key
``"flatgp_torch"``) has the same schema name and version as a single-output file, ``num_outputs``
:math:`p`, the user's metadata and a SHA-256 checksum of the rest of the header and of every
tensor (:func:`~flatgp_torch.gp.posterior_file.checksum`). Every section must have the same flat
state and inputs.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flatgp_torch._version import __version__
from flatgp_torch.gp.posterior_file import (
    SCHEMA_NAME,
    SCHEMA_VERSION,
    FloatArray,
    PosteriorFile,
    PosteriorFileError,
    checksum,
    decode_posterior,
    encode_posterior,
    read_payload,
    write_payload,
)
from flatgp_torch.schema import at_least, build, to_data

__all__ = ["MultiOutputHeader", "read_multi_output_file", "write_multi_output_file"]

_SECTION_PREFIX = "outputs.{}."


@dataclass(frozen=True)
class MultiOutputHeader:
    """The JSON header of a file of several flat outputs; ``outputs[i]`` is output i's section."""

    schema: str
    schema_version: int
    library_version: str
    num_outputs: int = field(metadata=at_least(2))
    outputs: tuple[Mapping[str, Any], ...]
    user: Mapping[str, Any]
    sha256: str = ""

    def __post_init__(self) -> None:
        if len(self.outputs) != self.num_outputs:
            raise ValueError(
                f"num_outputs is {self.num_outputs} but the header has {len(self.outputs)} sections"
            )


def write_multi_output_file(
    path: str | os.PathLike[str],
    sections: Sequence[PosteriorFile],
    user_metadata: Mapping[str, Any],
) -> Path:
    """Write the posteriors of ``p = len(sections) >= 2`` outputs to ``path`` atomically."""
    if len(sections) < 2:
        raise ValueError(f"a multi-output file needs >= 2 outputs, got {len(sections)}")
    shapes = {(section.state_dim, section.num_inputs) for section in sections}
    if len(shapes) != 1:
        raise ValueError(
            f"every output must have the same (state_dim, num_inputs), got {sorted(shapes)}"
        )
    headers, tensors = [], {}
    for i, section in enumerate(sections):
        header, section_tensors = encode_posterior(section)
        header["sha256"] = checksum(header, section_tensors)
        headers.append(header)
        tensors.update({_SECTION_PREFIX.format(i) + k: v for k, v in section_tensors.items()})
    header = MultiOutputHeader(
        schema=SCHEMA_NAME,
        schema_version=SCHEMA_VERSION,
        library_version=__version__,
        num_outputs=len(sections),
        outputs=tuple(headers),
        user=dict(user_metadata),
    )
    data = to_data(header)
    data["sha256"] = checksum(data, tensors)
    write_payload(path, data, tensors)
    return Path(path)


def read_multi_output_file(
    path: str | os.PathLike[str],
    payload: tuple[Mapping[str, Any], Mapping[str, FloatArray]] | None = None,
) -> tuple[tuple[PosteriorFile, ...], dict[str, Any]]:
    """The sections of a file written by :func:`write_multi_output_file` and its JSON header.

    :param payload: the file's ``(header, tensors)`` if already read with
        :func:`~flatgp_torch.gp.posterior_file.read_payload` (checksum verified).
    :raises PosteriorFileError: naming the file, as for a single-output file.
    """
    file = Path(path)
    raw, tensors = read_payload(file) if payload is None else payload
    try:
        header = build(MultiOutputHeader, raw, "header")
        sections = []
        for i, section in enumerate(header.outputs):
            prefix = _SECTION_PREFIX.format(i)
            own = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
            sections.append(decode_posterior(to_data(section), own))
    except (KeyError, TypeError, ValueError) as error:
        raise PosteriorFileError(f"{file}: {error}") from None
    if len({(s.state_dim, s.num_inputs) for s in sections}) != 1:
        raise PosteriorFileError(f"{file}: the outputs differ in state_dim or num_inputs")
    return tuple(sections), dict(raw)
