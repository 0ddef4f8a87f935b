"""Tests of qcp_agents.q_functions.base: what every Q-function shares (the prior before a fit, the
input checks, the constructors' checks, state_dict / load_state_dict), for both approximators."""

from __future__ import annotations

import numpy as np
import pytest
from q_function_data import simple_data

from qcp_agents.q_functions import GMRQFunction, MLPQFunction, QFunction


@pytest.mark.parametrize("cls", [GMRQFunction, MLPQFunction])
def test_prior_before_fit(cls):
    q = cls(3, 4, prior_variance=2.5)
    assert isinstance(q, QFunction) and not q.is_fitted and q.n_samples_fitted == 0
    mean, var = q.predict(np.zeros((2, 3)))
    np.testing.assert_array_equal(mean, np.zeros((2, 4)))
    np.testing.assert_array_equal(var, np.full((2, 4), 2.5))
    m, v = q.predict_actions(np.zeros((3, 3)), [0, 1, 3])
    np.testing.assert_array_equal(m, 0.0)
    np.testing.assert_array_equal(v, 2.5)


@pytest.mark.parametrize("cls", [GMRQFunction, MLPQFunction])
def test_validation_errors_name_the_argument(cls):
    q = cls(3, 4)
    x, a, y = simple_data(10)
    cases = [
        ((x[:, :2], a, y), "features"),
        ((x[0], a, y), "features"),
        ((np.where(np.arange(30).reshape(10, 3) == 4, np.nan, x), a, y), "features"),
        ((np.where(np.arange(30).reshape(10, 3) == 4, np.inf, x), a, y), "features"),
        ((x, a[:9], y), "actions"),
        ((x, np.r_[a[:9], 4], y), "actions"),
        ((x, np.r_[a[:9], -1], y), "actions"),
        ((x, a + 0.5, y), "actions"),
        ((x, a.astype(str), y), "actions"),
        ((x, a, y[:8]), "targets"),
        ((x, a, np.r_[y[:9], np.nan]), "targets"),
        ((x, a, y[:, None]), "targets"),
        ((x[:0], a[:0], y[:0]), "features"),
    ]
    for args, name in cases:
        with pytest.raises(ValueError, match=name):
            q.fit(*args)
    q.fit(x, a.astype(float), y)  # integral floats are accepted
    with pytest.raises(ValueError, match=r"features.*\(B, n_features=3\)"):
        q.predict(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="features must be finite"):
        q.predict(np.array([[0.0, np.nan, 1.0]]))
    with pytest.raises(ValueError, match="actions"):
        q.predict_actions(np.zeros((2, 3)), [0, 7])
    with pytest.raises(ValueError, match="actions"):
        q.predict_actions(np.zeros((2, 3)), [0])


def test_constructor_validation():
    with pytest.raises(ValueError, match="mode"):
        GMRQFunction(3, 4, mode="shared")
    with pytest.raises(ValueError, match="n_actions"):
        GMRQFunction(3, 0)
    with pytest.raises(ValueError, match="max_components"):
        GMRQFunction(3, 4, max_components=0)
    with pytest.raises(ValueError, match="held_out_fraction"):
        GMRQFunction(3, 4, held_out_fraction=1.0)
    with pytest.raises(ValueError, match="prior_variance"):
        MLPQFunction(3, 4, prior_variance=0.0)
    with pytest.raises(ValueError, match="seed"):
        MLPQFunction(3, 4, seed=-1)
    with pytest.raises(ValueError, match="criterion"):
        GMRQFunction(3, 4, criterion="aic")
