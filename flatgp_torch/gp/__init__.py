r"""The Gaussian-process side: the torch training half and the numpy runtime half.

Training (imports torch and gpytorch): :mod:`~flatgp_torch.gp.kernels`
(:class:`ControlAffineKernel`), :mod:`~flatgp_torch.gp.means` (:class:`AffineMean`),
:mod:`~flatgp_torch.gp.models` (:class:`ControlAffineGP`, :func:`fit_gp`) and
:mod:`~flatgp_torch.gp.export` (:func:`export_posterior`).

Runtime (numpy, scipy and safetensors only; never imports torch):
:mod:`~flatgp_torch.gp.posterior_file` (the pickle-free file format),
:mod:`~flatgp_torch.gp.np_kernels` (the stationary kernels in numpy) and
:mod:`~flatgp_torch.gp.posterior` (:func:`load_posterior`, :class:`AffinePosterior`).

The rule is enforced by ``tests/test_layers.py``: no runtime module imports a training module,
torch or gpytorch. This package's ``__init__`` imports nothing, so that importing the runtime
never pulls in the training half.
"""
