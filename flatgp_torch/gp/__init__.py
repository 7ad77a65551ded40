r"""The Gaussian-process side: the torch training half and the numpy runtime half.

Training (imports torch and gpytorch), one concept per module:

* :mod:`~flatgp_torch.gp.kernels` (:class:`ControlAffineKernel`) and
  :mod:`~flatgp_torch.gp.means` (:class:`AffineMean`): the prior;
* :mod:`~flatgp_torch.gp.model` (:class:`ControlAffineGP`, exact) and
  :mod:`~flatgp_torch.gp.sparse_model` (:class:`SparseControlAffineGP`, variational), with
  :mod:`~flatgp_torch.gp.training_data` (input checks) and
  :mod:`~flatgp_torch.gp.initialisation` (data-driven hyperparameters);
* :mod:`~flatgp_torch.gp.fit` (:func:`fit_gp`, :class:`FitRecord`) with its losses
  (:mod:`~flatgp_torch.gp.objectives`), restarts (:mod:`~flatgp_torch.gp.restarts`) and jitter
  escalation (:mod:`~flatgp_torch.gp.jitter`);
* :mod:`~flatgp_torch.gp.conversion` (gpytorch modules to numpy kernels),
  :mod:`~flatgp_torch.gp.export` (:func:`export_posterior`) and
  :mod:`~flatgp_torch.gp.sparse_arrays` (the arrays of a sparse posterior).

Runtime (numpy, scipy and safetensors only; never imports torch):
:mod:`~flatgp_torch.gp.defaults` (defaults shared with the config),
:mod:`~flatgp_torch.gp.posterior_file` (the pickle-free file format),
:mod:`~flatgp_torch.gp.np_kernels` (the stationary kernels in numpy) and
:mod:`~flatgp_torch.gp.posterior` (:func:`load_posterior`, :class:`AffinePosterior`).

The rule is enforced by ``tests/test_layers.py``: no runtime module imports a training module,
torch or gpytorch. This package's ``__init__`` imports nothing, so that importing the runtime
never pulls in the training half.
"""
