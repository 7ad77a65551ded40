"""FilterSettings is the one owner of the filter defaults: every solver and controller reads them."""

from __future__ import annotations

import inspect
import math

import numpy as np
import pytest

from flatgp_torch.control import (
    ConstrainedQP,
    ExactFilter,
    FilterSettings,
    SocpController,
    SocpFilter,
    lqr_clf,
    solve_filter,
    solve_filter_batch,
)
from flatgp_torch.control.settings import FILTER_METHODS

SETTING_NAMES = ("beta_half", "rho", "method", "u_min", "u_max")


@pytest.mark.parametrize(
    "callable_",
    [solve_filter, solve_filter_batch, ExactFilter, SocpFilter, SocpController, ConstrainedQP],
)
def test_no_other_default_for_a_setting(callable_):
    """A setting is either absent or defaults to None (meaning: FilterSettings()'s value)."""
    parameters = inspect.signature(callable_).parameters
    for name in ("beta_half", "rho", "method"):
        if name in parameters:
            assert parameters[name].default is None, (callable_, name)


class _Posterior:
    def affine_form(self, z):
        return np.array([0.1, 2.0]), np.array([[0.2, 0.01], [0.01, 0.1]])


def test_built_objects_carry_the_default_settings():
    defaults = FilterSettings()
    clf = lqr_clf(2, Q=[1.0, 1.0], R=0.1)
    socp = SocpController(_Posterior(), clf)
    assert socp.settings == defaults and socp.method == defaults.method
    assert ConstrainedQP(_Posterior(), clf, None).method == defaults.method
    for solver in (ExactFilter(), SocpFilter()):
        assert solver.settings == defaults
        assert (solver.beta_half, solver.rho) == (defaults.beta_half, defaults.rho)
        assert (solver.u_min, solver.u_max) == (-math.inf, math.inf)


def test_solve_filter_default_is_the_settings_method_and_weights():
    """Defaults, explicit settings and explicit keywords give the same bits for each method."""
    data = {"v_des": 3.0, "v_nom": 0.0, "w": 0.8, "h": 0.01}
    c, sigma = np.array([0.1, 2.0]), np.array([[0.2, 0.01], [0.01, 0.1]])
    defaults = FilterSettings()
    default = solve_filter(c, sigma, **data)
    by_keyword = solve_filter(
        c, sigma, **data, method=defaults.method, beta_half=defaults.beta_half, rho=defaults.rho
    )
    assert (default.u, default.d, default.status) == (by_keyword.u, by_keyword.d, by_keyword.status)
    for method in FILTER_METHODS:
        settings = FilterSettings(method=method, rho=100.0)
        by_settings = solve_filter(c, sigma, **data, settings=settings)
        by_keywords = solve_filter(c, sigma, **data, method=method, rho=100.0)
        # one cached SocpFilter serves both: Clarabel's last digits depend on the previous solve
        tolerance = 0.0 if method == "exact" else 1e-9
        assert by_settings.u == pytest.approx(by_keywords.u, rel=tolerance, abs=tolerance)
        assert by_settings.u != default.u  # rho reaches the solver


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"beta_half": -1.0}, "beta_half must be finite and >= 0"),
        ({"rho": 0.0}, "rho must be finite and > 0"),
        ({"method": "osqp"}, "method must be one of"),
        ({"input_bounds": (1.0, -1.0)}, "u_min must be <= u_max"),
        ({"input_bounds": (math.nan, 1.0)}, "not NaN"),
    ],
)
def test_settings_name_the_bad_value(kwargs, match):
    with pytest.raises(ValueError, match=match):
        FilterSettings(**kwargs)


def test_zero_width_bounds_are_valid_settings():
    assert FilterSettings(input_bounds=(0.5, 0.5)).u_min == 0.5
