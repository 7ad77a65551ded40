r"""The numpy runtime of the posterior of :math:`p` flat outputs, one control-affine GP each.

Output :math:`i` of a system with flat input :math:`v = (v_1, \dots, v_p) = \alpha(z) + \beta(z) u`
is learned by its own GP, :math:`v_i = \psi_i(z, u) + \eta_i`, with its own hyperparameters; the
GPs are independent, so at a flat state :math:`z` the posterior of :math:`v` is

.. math::

    \mathbb E[\psi_i(z, u)] = c_i^\top \bar u, \qquad
    \operatorname{Cov}[\psi_i(z, u), \psi_k(z, u)] = \delta_{ik}\, \bar u^\top \Sigma_i \bar u,
    \qquad \bar u = [1, u],

with :math:`(c_i, \Sigma_i)` the affine form of output :math:`i`
(:class:`~flatgp_torch.gp.posterior.AffinePosterior`). :meth:`MultiOutputPosterior.affine_form`
stacks them: ``c (..., p, m + 1)`` and ``Sigma (..., p, m + 1, m + 1)``, the contract of
DESIGN §5 that the multi-input filter reads. :func:`load_posterior` loads a file of one output
(returning today's :class:`~flatgp_torch.gp.posterior.AffinePosterior`, shapes unchanged) or of
several (:mod:`~flatgp_torch.gp.multi_output_file`). numpy, scipy and safetensors only.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from flatgp_torch.control.affine_form import AffineForm
from flatgp_torch.gp.multi_output_file import read_multi_output_file
from flatgp_torch.gp.posterior import AffinePosterior, PriorMean, posterior_from_contents
from flatgp_torch.gp.posterior_file import PosteriorFileError, decode_posterior, read_payload

__all__ = ["MultiOutputPosterior", "load_posterior"]

FloatArray = NDArray[np.float64]


class MultiOutputPosterior:
    r"""The independent posteriors of :math:`p` flat outputs, queried together.

    :param outputs: one posterior per flat output (any objects with ``affine_form`` and
        ``predict``, of the same ``state_dim`` and ``num_inputs``).
    :param metadata: the file's metadata, exposed as :attr:`metadata`.
    """

    def __init__(
        self, outputs: Sequence[AffinePosterior], metadata: Mapping[str, Any] | None = None
    ) -> None:
        if len(outputs) < 1:
            raise ValueError("a multi-output posterior needs at least one output")
        shapes = {(output.state_dim, output.num_inputs) for output in outputs}
        if len(shapes) != 1:
            raise ValueError(f"the outputs differ in (state_dim, num_inputs): {sorted(shapes)}")
        self.outputs = tuple(outputs)
        self._metadata = dict(metadata or {})

    @property
    def state_dim(self) -> int:
        """``n``, the length of the flat state ``z`` (all outputs' chains)."""
        return self.outputs[0].state_dim

    @property
    def num_inputs(self) -> int:
        """``m``."""
        return self.outputs[0].num_inputs

    @property
    def num_outputs(self) -> int:
        """``p``."""
        return len(self.outputs)

    @property
    def metadata(self) -> dict[str, Any]:
        """The file's JSON header (schema, sections, user metadata, ...)."""
        return self._metadata

    def affine_form(self, z: ArrayLike) -> AffineForm:
        r"""``c (..., p, m + 1)`` and ``Sigma (..., p, m + 1, m + 1)`` at ``z`` (``(n,)``, ``(B, n)``).

        Output :math:`i` has mean :math:`c_i^\top \bar u` and variance
        :math:`\bar u^\top \Sigma_i \bar u`.
        """
        forms = [output.affine_form(z) for output in self.outputs]
        return AffineForm(
            np.stack([form.c for form in forms], axis=-2),
            np.stack([form.Sigma for form in forms], axis=-3),
        )

    def predict(self, z: ArrayLike, u: ArrayLike) -> tuple[FloatArray, FloatArray]:
        r"""Latent mean and variance of every output, shape ``(..., p)`` each.

        :param z: ``(n,)`` or ``(B, n)``. :param u: ``(m,)`` or ``(B, m)`` (as
            :meth:`~flatgp_torch.gp.posterior.AffinePosterior.predict`).
        """
        predictions = [output.predict(z, u) for output in self.outputs]
        return (
            np.stack([mean for mean, _ in predictions], axis=-1),
            np.stack([var for _, var in predictions], axis=-1),
        )


def load_posterior(
    path: str | os.PathLike[str],
    *,
    prior_mean: PriorMean | Sequence[PriorMean | None] | None = None,
) -> AffinePosterior | MultiOutputPosterior:
    r"""Load a posterior file of one flat output or of several (numpy only; never unpickles).

    :param path: a file written by :func:`~flatgp_torch.gp.export.export_posterior`.
    :param prior_mean: as for :func:`flatgp_torch.gp.posterior.load_posterior`; for several
        outputs, one entry (or ``None``) per output.
    :returns: an :class:`~flatgp_torch.gp.posterior.AffinePosterior` for a file of one output
        (exactly what :func:`flatgp_torch.gp.posterior.load_posterior` returns), else a
        :class:`MultiOutputPosterior`.
    :raises ValueError: naming the file, as :func:`flatgp_torch.gp.posterior.load_posterior`.
    """
    payload = read_payload(path)
    header, tensors = payload
    if header.get("num_outputs", 1) == 1:
        try:
            contents = decode_posterior(header, tensors)
        except (KeyError, TypeError, ValueError) as error:
            raise PosteriorFileError(f"{Path(path)}: {error}") from None
        return posterior_from_contents(contents, header, path, prior_mean)  # type: ignore[arg-type]
    sections, header = read_multi_output_file(path, payload)
    means = [None] * len(sections) if prior_mean is None else list(prior_mean)  # type: ignore
    if len(means) != len(sections):
        raise ValueError(
            f"{Path(path)}: prior_mean has {len(means)} entries for {len(sections)} outputs"
        )
    outputs = [
        posterior_from_contents(section, header, path, mean)
        for section, mean in zip(sections, means, strict=True)
    ]
    return MultiOutputPosterior(outputs, metadata=header)
