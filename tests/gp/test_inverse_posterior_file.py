"""The inverse-GP file kind: round trip against the fitted gpytorch model, checksum, refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest
import safetensors.numpy
import torch

from flatgp_torch.gp.inverse_model import InverseGP, inverse_posterior_arrays
from flatgp_torch.gp.inverse_posterior_file import (
    INVERSE_ARRAYS,
    read_inverse_posterior_file,
    write_inverse_posterior_file,
)
from flatgp_torch.gp.posterior_file import PosteriorFileError, read_posterior_file
from flatgp_torch.pipelines.run_posteriors import load_inverse_posterior


def _model() -> InverseGP:
    rng = np.random.default_rng(3)
    x = torch.as_tensor(rng.uniform(-1, 1, size=(40, 4)))
    y = torch.sin(2 * x[:, 0]) - 0.3 * x[:, 3]
    model = InverseGP(x, y, constant_mean=True).double()
    model.likelihood.noise = 0.01
    model.eval()
    return model


def test_round_trip_predicts_like_gpytorch(tmp_path):
    model = _model()
    path = write_inverse_posterior_file(
        tmp_path / "inverse.safetensors", inverse_posterior_arrays(model), {"targets": "exact"}
    )
    posterior, header = load_inverse_posterior(path)
    assert header.kind == "inverse_gp" and header.user == {"targets": "exact"}
    assert header.input_layout == ("z", "v") and header.state_dim == 3
    rng = np.random.default_rng(4)
    query = torch.tensor(rng.uniform(-1, 1, size=(15, 4)), requires_grad=True)
    latent = model(query)
    mean = latent.mean
    (gradient,) = torch.autograd.grad(mean.sum(), query)
    prediction = posterior.predict(query[:, :3].detach().numpy(), query[:, 3].detach().numpy())
    np.testing.assert_allclose(prediction.mean, mean.detach().numpy(), atol=1e-9)
    np.testing.assert_allclose(prediction.variance, latent.variance.detach().numpy(), atol=1e-9)
    np.testing.assert_allclose(prediction.mean_derivative, gradient[:, 3].numpy(), atol=1e-8)
    assert posterior.noise_variance == pytest.approx(0.01)


def test_tampered_file_is_refused(tmp_path):
    path = write_inverse_posterior_file(
        tmp_path / "i.safetensors", inverse_posterior_arrays(_model())
    )
    tensors = safetensors.numpy.load_file(path)
    with open(path, "rb") as handle:
        data = handle.read()
    size = int.from_bytes(data[:8], "little")
    metadata = json.loads(data[8 : 8 + size])["__metadata__"]
    tensors["weights"] = tensors["weights"] + 1e-9
    safetensors.numpy.save_file(tensors, path, metadata=metadata)
    with pytest.raises(PosteriorFileError, match="checksum"):
        read_inverse_posterior_file(path)


def test_the_two_kinds_are_not_confused(tmp_path):
    path = write_inverse_posterior_file(
        tmp_path / "i.safetensors", inverse_posterior_arrays(_model())
    )
    with pytest.raises(PosteriorFileError, match=r"schema is not .flatgp_torch\.posterior."):
        read_posterior_file(path)


def test_arrays_missing_a_tensor_are_refused(tmp_path):
    arrays = inverse_posterior_arrays(_model())
    assert tuple(arrays) == INVERSE_ARRAYS
    arrays.pop("lengthscale")
    with pytest.raises(KeyError):
        write_inverse_posterior_file(tmp_path / "i.safetensors", arrays)
