"""Tests of qcp_agents.q_functions.mlp: MLPQFunction, the bootstrap ensemble of torch Q-networks."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from q_function_data import assert_sane, degenerate_cases, simple_data, simple_q

from qcp_agents.q_functions import MLPQFunction


def test_mlp_fits_a_simple_q_function():  # its fit time is measured by benchmarks/, not asserted here
    x, a, y = simple_data(3000, seed=20)
    q = MLPQFunction(3, 4, seed=0)
    q.fit(x, a, y)
    xt, at, _ = simple_data(1000, seed=21)
    mean, var = q.predict_actions(xt, at)
    truth = simple_q(xt, at)
    assert np.sqrt(np.mean((mean - truth) ** 2)) < 0.15 * truth.std()
    assert np.all(var > 0)
    # predictive variance grows away from the data
    far = q.predict(xt * 8)[1].mean()
    assert far > 2 * var.mean()


def test_mlp_deterministic_and_seed_dependent():
    x, a, y = simple_data(400, seed=22)
    kw = dict(epochs=5, min_steps=30)
    q1 = MLPQFunction(3, 4, seed=7, **kw).fit(x, a, y)
    q2 = MLPQFunction(3, 4, seed=7, **kw).fit(x, a, y)
    q3 = MLPQFunction(3, 4, seed=8, **kw).fit(x, a, y)
    for r1, r2 in zip(q1.predict(x), q2.predict(x)):
        np.testing.assert_array_equal(r1, r2)
    assert not np.array_equal(q1.predict(x)[0], q3.predict(x)[0])


def test_mlp_does_not_touch_global_torch_state():
    import torch

    threads = torch.get_num_threads()
    rng_state = torch.get_rng_state().clone()
    MLPQFunction(3, 4, seed=0, epochs=2, min_steps=10).fit(*simple_data(100))
    assert torch.get_num_threads() == threads
    assert torch.equal(torch.get_rng_state(), rng_state)


def test_mlp_pickle_round_trip():
    x, a, y = simple_data(300, seed=23)
    q = MLPQFunction(3, 4, seed=0, epochs=3, min_steps=60).fit(x, a, y)
    blob = pickle.dumps(q)
    q2 = pickle.loads(blob)
    for r1, r2 in zip(q.predict(x), q2.predict(x)):
        np.testing.assert_array_equal(r1, r2)
    assert b"torch" not in blob  # plain numpy weights


@pytest.mark.parametrize("case", ["one_sample", "constant_q", "identical_states",
                                  "all_features_constant", "one_action_only", "huge_scale"])
def test_mlp_degenerate_data(case):
    x, a, y = degenerate_cases()[case]
    # constant_q: enough gradient steps to converge (60 left seed 0 at 0.082 of a 0.1 tolerance)
    q = MLPQFunction(3, 4, seed=0, epochs=3, min_steps=600 if case == "constant_q" else 60).fit(x, a, y)
    probe = np.vstack([x[:3], np.full((1, 3), 1e4)])
    mean, var = q.predict(probe)
    assert_sane(mean, var, (probe.shape[0], 4))
    if case == "constant_q":
        np.testing.assert_allclose(mean[:3], 3.25, atol=0.1)
    unseen = q.samples_per_action_ == 0
    np.testing.assert_array_equal(mean[:, unseen], 0.0)
    np.testing.assert_array_equal(var[:, unseen], q.prior_variance)


def test_mlp_single_member_ensemble():
    x, a, y = simple_data(200, seed=24)
    q = MLPQFunction(3, 4, n_ensemble=1, seed=0, epochs=3, min_steps=20).fit(x, a, y)
    assert_sane(*q.predict(x[:5]), (5, 4))


@pytest.mark.parametrize("sizes", [(300,), (300, 300, 300), (250, 300, 280)])
@pytest.mark.parametrize("warm", [False, True])
def test_compiled_training_loop_is_the_torch_loop(sizes, warm):
    """The compiled loop (mlp._train_ensembles, numba) draws the torch loop's initialisation,
    bootstraps and mini-batches and takes the same Adam steps, its sums in another order: after a
    few steps its weights equal the torch loop's to float32 rounding, but for the rare weight whose
    gradient a rounding flips at a ReLU's kink (a pre-activation within 1e-6 of 0) or is itself
    near zero, where Adam's normalised update turns it into up to a step's size (lr): over a refit's hundreds of steps
    the two loops' networks part by such flips (docs/performance.md measures what it does to Q-hat)."""
    from qcp_agents.q_functions import mlp
    from qcp_agents.q_functions.kernels import train_members

    if not getattr(train_members, "compiled", False):
        pytest.skip("numba is not installed: the torch loop is the only one")

    def jobs(steps):
        out = []
        for i, n in enumerate(sizes):
            x, a, y = simple_data(n, seed=30 + i)
            q = MLPQFunction(3, 4, seed=i, epochs=3, min_steps=50, variance="predictive")
            if warm:
                q.fit(x[: n - 20], a[: n - 20], y[: n - 20])
            job = q._prepare(x, a, y)
            job["steps"] = steps
            out.append(job)
        return out

    for steps in (1, 5):
        compiled, reference = jobs(steps), jobs(steps)
        mlp._train_ensembles(compiled)
        mlp._train_ensembles_torch(reference)
        for c, r in zip(compiled, reference):
            np.testing.assert_array_equal(c["counts"], r["counts"])
            assert c["steps"] == r["steps"] == steps
            np.testing.assert_allclose(c["loss"], r["loss"], rtol=1e-5)
            diff = np.concatenate([np.abs(v1 - v2).ravel() for l1, l2 in zip(c["weights"], r["weights"])
                                   for v1, v2 in zip(l1, l2)])
            assert diff.max() <= c["q"].lr * steps           # no weight is more than its steps apart
            assert np.median(diff) <= 1e-6 * steps           # and the bulk are at rounding


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_row_codes_label_rows_equal_byte_for_byte(dtype):
    """The training loop and the distinct-row prediction read row_codes' codes as labels: equal
    rows (byte for byte, as np.unique over rows: 0.0 and -0.0 apart, a NaN equal to itself) share
    one, distinct rows never do, numbered in order of first appearance."""
    from qcp_agents.q_functions.kernels import row_codes

    rng = np.random.default_rng(0)
    x = np.concatenate([rng.integers(0, 3, (5000, 4)).astype(dtype),  # a lattice: few distinct rows
                        rng.normal(size=(300, 4)).astype(dtype),
                        np.array([[0.0] * 4, [-0.0] * 4, [np.nan] * 4, [np.nan] * 4], dtype=dtype)])
    codes, first = np.empty(len(x), dtype=np.int64), np.empty(len(x), dtype=np.int64)
    n = row_codes(np.ascontiguousarray(x).view(np.uint32), codes, first)
    rows = np.ascontiguousarray(x).view(np.dtype((np.void, x.dtype.itemsize * x.shape[1]))).ravel()
    assert n == len(np.unique(rows))
    assert (rows[first[:n]][codes] == rows).all()  # every row is its code's first row, byte for byte
    assert (np.diff(first[:n]) > 0).all() and codes[first[:n]].tolist() == list(range(n))
    assert codes[-4] != codes[-3] and codes[-2] == codes[-1]  # 0.0 / -0.0 apart, NaN rows together


@pytest.mark.parametrize("n, d, t", [(1, 2, 1), (7, 2, 3), (5000, 6, 300), (40000, 2, 45), (3000, 17, 3000)])
def test_coded_moments_are_numpy_s_mean_and_std_bit_for_bit(n, d, t):
    """A refit on coded rows standardises them without gathering them: the column means and
    standard deviations of ``table[codes]`` by numpy's own arithmetic (its row-order sums of a
    C-contiguous array of two or more columns), so the scaled inputs are the same bits."""
    from qcp_agents.q_functions.kernels import coded_moments

    rng = np.random.default_rng(n + d)
    for table in (rng.normal(size=(t, d)) * np.exp(3 * rng.normal(size=(1, d))) + 10 * rng.normal(size=(1, d)),
                  rng.integers(-5, 6, (t, d)).astype(float)):  # a lattice's few values
        table[rng.random(table.shape) < 0.1] = -0.0
        codes = rng.integers(0, t, n)
        mean, std = np.empty(d), np.empty(d)
        coded_moments(table, codes, mean, std)
        rows = table[codes]
        np.testing.assert_array_equal(mean.view(np.uint64), rows.mean(axis=0).view(np.uint64))
        np.testing.assert_array_equal(std.view(np.uint64), rows.std(axis=0).view(np.uint64))


@pytest.mark.parametrize("variance", ["epistemic", "predictive"])
@pytest.mark.parametrize("d", [1, 2, 6])
def test_a_fit_on_coded_rows_is_the_fit_on_the_rows_bit_for_bit(d, variance):
    """MLPQFunction fitted on CodedRows (a table of distinct rows and every sample's code, what a
    planner keeps) computes the very fit of the rows themselves: weights, scaling, noise, fresh
    and warm, one approximator or two batched."""
    from qcp_agents.q_functions.base import CodedRows

    rng = np.random.default_rng(d)
    tables = [rng.integers(-4, 5, (60, d)).astype(float) for _ in range(2)]
    codes = [rng.integers(0, 60, n) for n in (700, 650)]
    actions = [rng.integers(0, 3, len(c)) for c in codes]
    kw = dict(n_ensemble=3, hidden=(8, 8), warm_steps=7, min_steps=20, max_steps=20, variance=variance)
    plain = [MLPQFunction(d, 3, seed=s, **kw) for s in (0, 1)]
    coded = [MLPQFunction(d, 3, seed=s, **kw) for s in (0, 1)]
    for refit in range(2):  # fresh, then warm
        targets = [t[c].sum(axis=1) * 0.1 + a + 0.01 * refit for t, c, a in zip(tables, codes, actions)]
        MLPQFunction.fit_many([(q, t[c], a, y) for q, t, c, a, y in zip(plain, tables, codes, actions, targets)])
        MLPQFunction.fit_many([(q, CodedRows(t, c), a, y) for q, t, c, a, y in zip(coded, tables, codes, actions, targets)])
        for p, q in zip(plain, coded):
            assert p.n_samples_fitted == q.n_samples_fitted
            for (Wp, bp), (Wq, bq) in zip(p._weights, q._weights):
                np.testing.assert_array_equal(Wp, Wq)
                np.testing.assert_array_equal(bp, bq)
            for key in ("s_mean", "s_std", "q_mean", "q_std"):
                np.testing.assert_array_equal(p._scaling[key], q._scaling[key])
            np.testing.assert_array_equal(p.noise_var_, q.noise_var_)
            np.testing.assert_array_equal(p.predict_mean(tables[0]), q.predict(tables[0])[0])
