r"""A prior mean that is affine in the inputs, built from a nominal model.

With a nominal model :math:`\hat\alpha, \hat\beta` of the flat input, the prior mean

.. math::

    m(z, u) = \hat\alpha(z) + \sum_{j=1}^{m} \hat\beta_j(z)\, u_j

lets the GP learn only the residual :math:`\psi - m`. Because :math:`m` is affine in :math:`u`,
the posterior mean stays affine and the posterior variance quadratic in :math:`u`.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import torch
from gpytorch.means import Mean

__all__ = ["AffineMean"]

TensorFn = Callable[[torch.Tensor], torch.Tensor]


class _NominalSystem(Protocol):
    """The part of ``flatgp_torch.systems.FlatSystem`` that :meth:`AffineMean.from_system` uses."""

    name: str
    num_inputs: int
    params: Any

    def alpha(self, z: torch.Tensor) -> torch.Tensor: ...

    def beta(self, z: torch.Tensor) -> torch.Tensor: ...


class AffineMean(Mean):
    r"""Prior mean :math:`m(z, u) = \hat\alpha(z) + \sum_j \hat\beta_j(z) u_j` on inputs ``[z, u]``.

    Inputs have shape ``(..., N, n + m)``: the last ``m = num_inputs`` columns are :math:`u`.

    :param alpha_fn: :math:`\hat\alpha`, maps ``z`` of shape ``(..., N, n)`` to ``(..., N)``.
    :param beta_fn: :math:`\hat\beta`, maps ``z`` to ``(..., N)`` when ``m == 1`` and to
        ``(..., N, m)`` otherwise. Both must be differentiable torch functions of ``z`` if
        gradients are needed, and have no trainable parameters of their own.
    :param num_inputs: :math:`m`.
    :param spec: optional JSON-serialisable description of the mean, recorded by the posterior
        exporter so that the numpy runtime can rebuild it, e.g.
        ``{"system": "quadrotor_1d", "params": {"mass": 1.0}}``.

    Example:
        >>> import torch
        >>> mean = AffineMean(lambda z: -9.81 + 0 * z[..., 0], lambda z: 2.0 + 0 * z[..., 0])
        >>> x = torch.tensor([[0.0, 0.0, 1.5]], dtype=torch.float64)   # z = (0, 0), u = 1.5
        >>> mean(x)
        tensor([-6.8100], dtype=torch.float64)
    """

    def __init__(
        self,
        alpha_fn: TensorFn,
        beta_fn: TensorFn,
        *,
        num_inputs: int = 1,
        spec: Mapping[str, Any] | None = None,
    ) -> None:
        if not callable(alpha_fn):
            raise TypeError(f"alpha_fn must be callable, got {type(alpha_fn).__name__}")
        if not callable(beta_fn):
            raise TypeError(f"beta_fn must be callable, got {type(beta_fn).__name__}")
        if isinstance(num_inputs, bool) or not isinstance(num_inputs, int) or num_inputs < 1:
            raise ValueError(f"num_inputs must be a positive int, got {num_inputs!r}")
        if spec is not None:
            if not isinstance(spec, Mapping):
                raise TypeError(f"spec must be a mapping or None, got {type(spec).__name__}")
            try:
                spec = json.loads(json.dumps(dict(spec)))
            except (TypeError, ValueError) as error:
                raise TypeError(f"spec must be JSON-serialisable: {error}") from error
        super().__init__()
        self.alpha_fn = alpha_fn
        self.beta_fn = beta_fn
        self.num_inputs = num_inputs
        self.spec: dict[str, Any] | None = spec

    @classmethod
    def from_system(cls, system: _NominalSystem, output: int | None = None) -> AffineMean:
        r"""The mean :math:`\hat\alpha + \hat\beta u` of a nominal :class:`~flatgp_torch.systems.FlatSystem`;
        for a system of :math:`p > 1` flat outputs, the mean :math:`\hat\alpha_i + \hat\beta_i u`
        of flat output ``output`` :math:`= i` (required then; one GP per output).

        ``spec`` is ``{"system": system.name, "params": dataclasses.asdict(system.params)}`` (with
        ``"output": i`` for one output of several), enough for ``systems.make_system`` to rebuild
        the same model without torch.
        """
        if not dataclasses.is_dataclass(getattr(system, "params", None)):
            raise TypeError(
                f"system.params must be a dataclass instance, got {type(system.params).__name__}"
            )
        spec: dict[str, Any] = {"system": system.name, "params": dataclasses.asdict(system.params)}
        outputs = getattr(system, "num_outputs", 1)
        if outputs == 1:
            if output not in (None, 0):
                raise ValueError(f"output: {system.name} has one flat output, got output={output}")
            return cls(system.alpha, system.beta, num_inputs=system.num_inputs, spec=spec)
        if output is None or not 0 <= output < outputs:
            raise ValueError(
                f"output: {system.name} has {outputs} flat outputs; pass output=i with "
                f"0 <= i < {outputs} (one GP per output), got {output}"
            )
        spec["output"] = output
        return cls(
            lambda z: system.alpha(z)[..., output],
            lambda z: system.beta(z)[..., output, :],
            num_inputs=system.num_inputs,
            spec=spec,
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        r""":math:`\hat\alpha(z) + \sum_j \hat\beta_j(z) u_j`, shape ``(..., N)``."""
        m = self.num_inputs
        if x.size(-1) <= m:
            raise ValueError(
                f"inputs need n + m columns with n >= 1 and m = num_inputs = {m}, got {x.size(-1)} columns"
            )
        z, u = x[..., :-m], x[..., -m:]
        alpha = self.alpha_fn(z)
        beta = self.beta_fn(z)
        if alpha.shape != x.shape[:-1]:
            raise ValueError(
                f"alpha_fn returned shape {tuple(alpha.shape)}, expected {tuple(x.shape[:-1])}"
            )
        expected_beta = x.shape[:-1] if m == 1 else u.shape
        if beta.shape != expected_beta:
            raise ValueError(
                f"beta_fn returned shape {tuple(beta.shape)}, expected {tuple(expected_beta)}"
            )
        if m == 1:
            return alpha + beta * u[..., 0]
        return alpha + (beta * u).sum(dim=-1)
