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
  :mod:`~flatgp_torch.gp.export` (:func:`export_posterior`),
  :mod:`~flatgp_torch.gp.sparse_arrays` and :mod:`~flatgp_torch.gp.sparse_export` (the arrays
  and the file of a sparse posterior);
* :mod:`~flatgp_torch.gp.multi_output` (:func:`fit_multi_output`: one GP per flat output, trained
  as one batch);
* :mod:`~flatgp_torch.gp.inverse_model` (the inverse GP of the robust LQR of [5]).

Runtime (numpy, scipy and safetensors only; never imports torch):
:mod:`~flatgp_torch.gp.defaults` (defaults shared with the config),
:mod:`~flatgp_torch.gp.posterior_file` (the pickle-free file format),
:mod:`~flatgp_torch.gp.np_kernels` (the stationary kernels in numpy),
:mod:`~flatgp_torch.gp.posterior` (:class:`AffinePosterior`, one flat output, exact or sparse),
:mod:`~flatgp_torch.gp.multi_output_file` and :mod:`~flatgp_torch.gp.multi_output_posterior`
(:class:`MultiOutputPosterior`; its :func:`load_posterior` is the public one: a one-output file
gives an :class:`AffinePosterior`) and :mod:`~flatgp_torch.gp.inverse_posterior`.

The rule is enforced by ``tests/test_layers.py``: no runtime module imports a training module,
torch or gpytorch. This package's ``__init__`` imports nothing, so that importing the runtime
never pulls in the training half.
"""
