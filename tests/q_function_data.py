"""The synthetic data the Q-function tests share (tests/test_gmr.py, test_q_function_base.py,
test_gmr_q_function.py, test_mlp_q_function.py)."""

from __future__ import annotations

import numpy as np

from qcp_agents import gmr as G


MODES = ("joint", "per_action")


def random_spd(rng, d, scale=1.0):
    a = rng.normal(size=(d, d))
    return scale * (a @ a.T / d + 0.3 * np.eye(d))


def random_mixture(rng, k, d):
    w = rng.dirichlet(np.ones(k) * 2)
    means = rng.normal(0, 2, (k, d))
    covs = np.stack([random_spd(rng, d) for _ in range(k)])
    return G.Mixture(w, means, covs)


def simple_q(x, a):
    return np.sin(2 * x[:, 0]) * (a - 1.5) + 0.5 * a + 0.3 * x[:, 1]


def simple_data(n, f=3, n_actions=4, seed=0, noise=0.02):
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1, 1, (n, f))
    a = rng.integers(0, n_actions, n)
    return x, a, simple_q(x, a) + noise * rng.normal(size=n)


def assert_sane(mean, var, shape):
    assert mean.shape == shape and var.shape == shape
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(var))
    assert np.all(var > 0)


def degenerate_cases():
    rng = np.random.default_rng(13)
    x = rng.normal(size=(40, 3))
    a = rng.integers(0, 4, 40)
    y = rng.normal(size=40)
    collinear = np.column_stack([x[:, 0], 2 * x[:, 0] + 1, -x[:, 0]])
    return {
        "one_sample": (x[:1], a[:1], y[:1]),
        "two_samples": (x[:2], a[:2], y[:2]),
        "fewer_than_components": (x[:4], a[:4], y[:4]),
        "constant_q": (x, a, np.full(40, 3.25)),
        "constant_feature": (np.column_stack([x[:, :2], np.full(40, 7.0)]), a, y),
        "all_features_constant": (np.full((40, 3), -1.0), a, y),
        "collinear_features": (collinear, a, y),
        "identical_states": (np.repeat(x[:1], 40, axis=0), a, y),
        "identical_samples": (np.repeat(x[:1], 40, axis=0), np.zeros(40, int), np.ones(40)),
        "one_action_only": (x, np.full(40, 2), y),
        "huge_scale": (x * 1e6, a, y * 1e5),
        "tiny_scale": (x * 1e-8, a, y * 1e-9),
    }
