"""Tests of qcp_agents.q_functions.base: what every Q-function shares (the prior before a fit, the
input checks, the constructors' checks, state_dict / load_state_dict), for both approximators."""

from __future__ import annotations

import json

import numpy as np
import pytest
from q_function_data import simple_data

from qcp_agents.q_functions import GMRQFunction, MLPQFunction, QFunction
from qcp_agents.q_functions.base import STATE_VERSION
from qcp_agents.serialization import decode, encode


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


# ------------------------------------------------------------------------------------------
# state_dict / load_state_dict and the state's version
# ------------------------------------------------------------------------------------------


def fitted(cls, seed=0):
    x, a, y = simple_data(300, seed=seed)
    kwargs = dict(epochs=3, min_steps=30) if cls is MLPQFunction else {}
    return cls(3, 4, seed=0, **kwargs).fit(x, a, y), x, a, y


def as_version_1(state):
    """The state as qcp-bench wrote it before the version tag: untagged, and with GMRQFunction's two
    settings that are fixed constants since."""
    old = {k: v for k, v in state.items() if k != "state_version"}
    if state["q_function_class"] == "GMRQFunction":
        old.update(fit_threads=1, min_split_samples=20)
    return old


def assert_same_q(q1, q2, x):
    for r1, r2 in zip(q1.predict(x), q2.predict(x)):
        np.testing.assert_array_equal(r1, r2)


@pytest.mark.parametrize("cls", [GMRQFunction, MLPQFunction])
def test_state_round_trips_at_the_current_version(cls):
    q, x, a, y = fitted(cls)
    state = q.state_dict()
    assert state["state_version"] == STATE_VERSION == 2
    arrays = {}
    saved = decode(json.loads(json.dumps(encode(state, arrays))), arrays)   # as a model file holds it
    other = cls(3, 4)
    other.load_state_dict(saved)
    assert_same_q(q, other, x)
    assert_same_q(q.fit(x[:200], a[:200], y[:200]), other.fit(x[:200], a[:200], y[:200]), x)   # and refits alike


@pytest.mark.parametrize("cls", [GMRQFunction, MLPQFunction])
def test_a_version_1_state_loads_as_saved(cls):
    q, x, a, y = fitted(cls)
    other = cls(3, 4)
    other.load_state_dict(as_version_1(q.state_dict()))
    assert_same_q(q, other, x)
    assert other.state_dict().keys() == q.state_dict().keys()   # now a version-2 state
    assert_same_q(q.fit(x[:200], a[:200], y[:200]), other.fit(x[:200], a[:200], y[:200]), x)


@pytest.mark.parametrize("cls", [GMRQFunction, MLPQFunction])
@pytest.mark.parametrize("version", [0, 3, "2"])
def test_an_unknown_state_version_is_refused_with_both_versions(cls, version):
    q, x, _, _ = fitted(cls)
    state = {**q.state_dict(), "state_version": version}
    other = cls(3, 4)
    with pytest.raises(ValueError, match=rf"state of version {version!r}: this qcp-bench reads version 2"):
        other.load_state_dict(state)
    assert not other.is_fitted   # nothing half-loaded


def test_a_state_without_an_attribute_is_refused_not_defaulted():
    """MLP states written before warm_steps existed (2026-12-14) loaded through a class-level 50 that
    differed from the constructor's 30; now such a state is refused, naming what it lacks."""
    q, _, _, _ = fitted(MLPQFunction)
    state = as_version_1(q.state_dict())
    del state["warm_steps"]
    with pytest.raises(ValueError, match=r"version 1 as version 2: it lacks \['warm_steps'\]"):
        MLPQFunction(3, 4).load_state_dict(state)
    with pytest.raises(ValueError, match=r"has \['extra'\] besides"):
        MLPQFunction(3, 4).load_state_dict({**q.state_dict(), "extra": 1})


@pytest.mark.parametrize("cls", [QFunction, GMRQFunction, MLPQFunction])
def test_no_class_level_state(cls):
    """Every attribute an instance holds is its own: none shadows a class attribute (a class-level
    ``_selected_at = []`` was one list shared by every instance)."""
    q = cls(3, 4)
    class_attributes = {name for klass in cls.__mro__ for name in vars(klass)}
    assert not set(vars(q)) & class_attributes
