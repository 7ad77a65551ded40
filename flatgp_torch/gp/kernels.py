r"""The control-affine kernel of Greeff, Hall & Schoellig (CDC 2021), eq. (10).

A control-affine flat input :math:`v = \psi(z, u) = \alpha(z) + \beta(z)^\top u` with independent
GP priors :math:`\alpha \sim \mathcal{GP}(0, k_\alpha)` and
:math:`\beta_j \sim \mathcal{GP}(0, k_{\beta_j})` is itself a GP on the joint input
:math:`x = [z, u]` with covariance

.. math::

    k\big((z, u), (z', u')\big) = k_\alpha(z, z') + \sum_{j=1}^{m} u_j\, k_{\beta_j}(z, z')\, u'_j .

Its posterior mean is affine and its posterior variance quadratic in :math:`u` (eqs. 11-12),
which is what makes the stability filter a second-order cone program.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence

import torch
from gpytorch.kernels import Kernel
from linear_operator import to_dense

__all__ = ["ControlAffineKernel"]


def _map_batch_preserving_active_dims(
    kernel: Kernel, batch_op: Callable[[Kernel], Kernel]
) -> Kernel:
    r"""Apply a batch operation (indexing, expansion) to a copy of ``kernel``.

    gpytorch stores ``active_dims`` as a buffer, and its ``__getitem__``/``expand_batch`` index or
    expand every buffer as if it had batch dimensions, which corrupts ``active_dims``
    (cornellius-gp/gpytorch#2591). The buffers are therefore detached from a copy, the operation
    is applied, and they are put back on the corresponding modules of the result.
    """
    stripped = copy.deepcopy(kernel)
    saved: dict[str, torch.Tensor] = {}
    for name, module in stripped.named_modules():
        if isinstance(module, Kernel) and module.active_dims is not None:
            saved[name] = module.active_dims
            module.active_dims = None
    result = batch_op(stripped)
    modules = dict(result.named_modules())
    for name, active_dims in saved.items():
        modules[name].active_dims = active_dims
    return result


class ControlAffineKernel(Kernel):
    r"""Covariance of :math:`\psi(z, u) = \alpha(z) + \sum_j \beta_j(z) u_j` on inputs :math:`[z, u]`.

    .. math::

        k\big((z, u), (z', u')\big) = k_\alpha(z, z') + \sum_{j=1}^{m} u_j\, k_{\beta_j}(z, z')\, u'_j

    Inputs are laid out as ``x = [z, u]`` with shape ``(..., N, n + m)``: the last
    ``m = num_inputs`` columns are the inputs :math:`u`, the first ``n`` the flat state :math:`z`
    (after this kernel's ``active_dims``, if any, are applied by gpytorch's ``__call__``). The
    sub-kernels only ever see the :math:`z` columns; their own ``active_dims`` index into those.

    The kernel has no hyperparameters of its own and no own ``batch_shape``: its batch shape is the
    broadcast of the sub-kernels' batch shapes. ``kernel[i]`` and ``expand_batch`` index / expand
    every sub-kernel and keep every ``active_dims`` intact.

    :param alpha_kernel: :math:`k_\alpha`, any gpytorch kernel on :math:`z`.
    :param beta_kernel: :math:`k_\beta`, either one gpytorch kernel shared by all inputs or a
        sequence of ``num_inputs`` kernels, one per input.
    :param num_inputs: :math:`m`, the number of inputs (trailing columns of ``x``).
    :param kwargs: passed to :class:`gpytorch.kernels.Kernel` (e.g. ``active_dims``); a
        ``batch_shape`` is rejected because it is inherited from the sub-kernels.

    Example:
        >>> import torch
        >>> from gpytorch.kernels import RBFKernel, ScaleKernel
        >>> kernel = ControlAffineKernel(ScaleKernel(RBFKernel()), ScaleKernel(RBFKernel()))
        >>> x = torch.randn(5, 3, dtype=torch.float64)        # z = x[:, :2], u = x[:, 2]
        >>> covar = kernel(x).to_dense()                     # (5, 5)
        >>> k_beta = kernel.beta_covar(x, x)                 # (5, 5), m == 1
        >>> u = x[:, 2]
        >>> bool(torch.allclose(covar, kernel.alpha_covar(x, x) + u[:, None] * k_beta * u))
        True
    """

    def __init__(
        self,
        alpha_kernel: Kernel,
        beta_kernel: Kernel | Sequence[Kernel],
        num_inputs: int = 1,
        **kwargs,
    ) -> None:
        if "batch_shape" in kwargs:
            raise TypeError(
                "ControlAffineKernel takes no batch_shape: it is the broadcast of the sub-kernels' batch shapes"
            )
        if isinstance(num_inputs, bool) or not isinstance(num_inputs, int) or num_inputs < 1:
            raise ValueError(f"num_inputs must be a positive int, got {num_inputs!r}")
        if not isinstance(alpha_kernel, Kernel):
            raise TypeError(
                f"alpha_kernel must be a gpytorch Kernel, got {type(alpha_kernel).__name__}"
            )
        beta_kernels = [beta_kernel] if isinstance(beta_kernel, Kernel) else list(beta_kernel)
        for j, kernel in enumerate(beta_kernels):
            if not isinstance(kernel, Kernel):
                raise TypeError(
                    f"beta_kernel[{j}] must be a gpytorch Kernel, got {type(kernel).__name__}"
                )
        if len(beta_kernels) not in (1, num_inputs):
            raise ValueError(
                f"beta_kernel must be one kernel or num_inputs={num_inputs} kernels, got {len(beta_kernels)}"
            )
        super().__init__(**kwargs)
        self.alpha_kernel = alpha_kernel
        self.beta_kernels = torch.nn.ModuleList(beta_kernels)
        self.num_inputs = num_inputs

    @property
    def shared_beta(self) -> bool:
        r"""Whether one :math:`k_\beta` is shared by all inputs (always True when ``m == 1``)."""
        return len(self.beta_kernels) == 1

    @property
    def is_stationary(self) -> bool:
        r"""Always False: the :math:`u_j u'_j` factors make the kernel non-stationary."""
        return False

    @property
    def beta_kernel(self) -> Kernel:
        r"""The one :math:`k_\beta` shared by all inputs (the constructor's ``beta_kernel``).

        With ``m`` separate kernels there is no single one: an ``AttributeError`` then names
        ``beta_kernels`` and :meth:`beta_kernel_for`.
        """
        beta_kernels = self.beta_kernels
        if len(beta_kernels) == 1:
            return beta_kernels[0]
        raise AttributeError(
            f"this ControlAffineKernel has {len(beta_kernels)} separate beta kernels, one per "
            "input: use kernel.beta_kernels[j] or kernel.beta_kernel_for(j)"
        )

    def __getattr__(self, name: str):
        if name == "beta_kernel":
            # Reached only when the property raised; torch's Module.__getattr__ would replace
            # its message by a bare "no attribute", so raise it again from here.
            return type(self).beta_kernel.fget(self)
        return super().__getattr__(name)

    def beta_kernel_for(self, j: int) -> Kernel:
        r""":math:`k_{\beta_j}`, the kernel of input ``j`` (``0 <= j < num_inputs``)."""
        if not 0 <= j < self.num_inputs:
            raise IndexError(f"input index j={j} out of range for num_inputs={self.num_inputs}")
        return self.beta_kernels[0 if self.shared_beta else j]

    def _split(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Split ``(..., N, n + m)`` inputs into ``z`` (..., N, n) and ``u`` (..., N, m)."""
        if x.size(-1) <= self.num_inputs:
            raise ValueError(
                f"inputs need n + m columns with n >= 1 and m = num_inputs = {self.num_inputs}, "
                f"got {x.size(-1)} columns"
            )
        return x[..., : -self.num_inputs], x[..., -self.num_inputs :]

    def _select_active(self, x: torch.Tensor) -> torch.Tensor:
        if self.active_dims is None:
            return x
        return x.index_select(-1, self.active_dims)

    def _beta_blocks(self, z1: torch.Tensor, z2: torch.Tensor, diag: bool) -> list[torch.Tensor]:
        r"""Dense :math:`k_{\beta_j}(z_1, z_2)` for every input j (evaluated once if shared)."""
        blocks = [to_dense(kernel(z1, z2, diag=diag)) for kernel in self.beta_kernels]
        return blocks * self.num_inputs if self.shared_beta else blocks

    def forward(
        self,
        x1: torch.Tensor,
        x2: torch.Tensor,
        diag: bool = False,
        last_dim_is_batch: bool = False,
        **params,
    ) -> torch.Tensor:
        r"""Dense :math:`k_\alpha(Z_1, Z_2) + \sum_j \operatorname{diag}(u_{1j}) K_{\beta_j} \operatorname{diag}(u_{2j})`.

        With ``diag=True`` (requires ``x1 == x2``) returns
        :math:`k_\alpha(z_i, z_i) + \sum_j u_{ij}^2 k_{\beta_j}(z_i, z_i)`, shape ``(..., N)``.
        """
        if last_dim_is_batch:
            raise ValueError("ControlAffineKernel does not support last_dim_is_batch=True")
        z1, u1 = self._split(x1)
        z2, u2 = self._split(x2)
        covar = to_dense(self.alpha_kernel(z1, z2, diag=diag))
        for j, beta_block in enumerate(self._beta_blocks(z1, z2, diag)):
            if diag:
                covar = torch.addcmul(covar, u1[..., j] * u2[..., j], beta_block)
            else:
                covar = torch.addcmul(covar, u1[..., :, j, None] * u2[..., None, :, j], beta_block)
        return covar

    def alpha_covar(
        self, x1: torch.Tensor, x2: torch.Tensor | None = None, *, diag: bool = False
    ) -> torch.Tensor:
        r"""Dense :math:`k_\alpha(Z_1, Z_2)` from full inputs ``[z, u]``: ``(..., N1, N2)``, or ``(..., N)`` if ``diag``."""
        x1 = self._select_active(x1)
        x2 = x1 if x2 is None else self._select_active(x2)
        return to_dense(self.alpha_kernel(self._split(x1)[0], self._split(x2)[0], diag=diag))

    def beta_covar(
        self, x1: torch.Tensor, x2: torch.Tensor | None = None, *, diag: bool = False
    ) -> torch.Tensor:
        r"""Dense :math:`k_{\beta_j}(Z_1, Z_2)` from full inputs ``[z, u]``, without the :math:`u` factors.

        Shape ``(..., m, N1, N2)`` (``(..., m, N)`` if ``diag``), block ``j`` for input ``j``;
        when ``m == 1`` the input axis is dropped: ``(..., N1, N2)`` (``(..., N)`` if ``diag``).
        """
        x1 = self._select_active(x1)
        x2 = x1 if x2 is None else self._select_active(x2)
        blocks = self._beta_blocks(self._split(x1)[0], self._split(x2)[0], diag)
        if self.num_inputs == 1:
            return blocks[0]
        blocks = torch.broadcast_tensors(*blocks)
        axis = -2 if diag else -3
        return torch.stack(blocks, dim=axis)

    def _map_children(self, child_op: Callable[[Kernel], Kernel]) -> ControlAffineKernel:
        new_kernel = copy.deepcopy(self)
        new_kernel.alpha_kernel = _map_batch_preserving_active_dims(self.alpha_kernel, child_op)
        new_kernel.beta_kernels = torch.nn.ModuleList(
            [_map_batch_preserving_active_dims(kernel, child_op) for kernel in self.beta_kernels]
        )
        return new_kernel

    def __getitem__(self, index) -> ControlAffineKernel:
        r"""Index the batch dimensions of every sub-kernel (after broadcasting them to ``batch_shape``)."""
        batch_shape = self.batch_shape
        if len(batch_shape) == 0:
            return self

        def index_child(kernel: Kernel) -> Kernel:
            if len(kernel.batch_shape) == 0:
                return kernel
            return kernel.expand_batch(batch_shape)[index]

        return self._map_children(index_child)

    def expand_batch(self, *sizes: torch.Size | tuple[int, ...] | int) -> ControlAffineKernel:
        r"""A copy whose sub-kernels all have batch shape ``sizes`` (broadcast from the current one)."""
        if len(sizes) == 1 and not isinstance(sizes[0], int):
            new_batch_shape = torch.Size(sizes[0])
        elif all(isinstance(size, int) for size in sizes):
            new_batch_shape = torch.Size(sizes)
        else:
            raise TypeError(f"expand_batch takes a batch shape or ints, got {sizes!r}")
        if new_batch_shape == self.batch_shape:
            return self
        try:
            compatible = (
                torch.broadcast_shapes(new_batch_shape, self.batch_shape) == new_batch_shape
            )
        except RuntimeError:
            compatible = False
        if not compatible:
            raise ValueError(
                f"cannot expand a kernel with batch shape {tuple(self.batch_shape)} to {tuple(new_batch_shape)}"
            )
        return self._map_children(lambda kernel: kernel.expand_batch(new_batch_shape))
