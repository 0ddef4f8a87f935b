"""Tests of qcp_agents.q_functions.gmr_q: GMRQFunction (the fast prediction against the mixture math
and the gmr package, the BIC's choice of K, degenerate data, determinism) and its incremental
refits (warm_start, reselect_every, reselect_growth, max_fit_samples)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from q_function_data import MODES, assert_sane, degenerate_cases, random_mixture, simple_data, simple_q

from qcp_agents import gmr as G
from qcp_agents.q_functions import GMRQFunction


def test_gmrqfunction_k1_matches_closed_form_of_its_gaussian():
    x, a, y = simple_data(200, seed=3)
    q = GMRQFunction(3, 4, max_components=1, mode="joint", seed=0).fit(x, a, y)
    mix = q.mixture_
    mu, S = mix.means[0], mix.covariances[0]
    u = np.hstack([x[:20], a[:20, None]])
    Sxx, Sxy, Syy = S[:-1, :-1], S[:-1, -1], S[-1, -1]
    expected = mu[-1] + (u - mu[:-1]) @ np.linalg.solve(Sxx, Sxy)
    mean, var = q.predict_actions(x[:20], a[:20])
    np.testing.assert_allclose(mean, expected, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(var, Syy - Sxy @ np.linalg.solve(Sxx, Sxy), rtol=1e-10)


def test_fast_path_matches_gmr_package_on_fitted_joint_mixture():
    gmr = pytest.importorskip("gmr")
    rng = np.random.default_rng(2)
    centres = rng.normal(0, 4, (3, 4))
    comp = rng.integers(0, 3, 1500)
    x = centres[comp] + rng.normal(0, 0.5, (1500, 4))
    a = rng.integers(0, 3, 1500)
    y = np.cos(x[:, 0]) + comp + 0.1 * a
    q = GMRQFunction(4, 3, max_components=4, mode="joint", seed=0).fit(x, a, y)
    assert q.n_components_ > 1
    mix = q.mixture_
    g = gmr.GMM(mix.n_components, mix.weights, mix.means, mix.covariances)
    xt = x[:300] + rng.normal(0, 0.3, (300, 4))
    mean, var = q.predict(xt)
    for act in range(3):
        u = np.hstack([xt, np.full((300, 1), act)])
        np.testing.assert_allclose(mean[:, act], g.predict(np.arange(5), u)[:, 0],
                                   rtol=1e-8, atol=1e-8)
        ref_mean, ref_var = G.gmr_predict(mix, u)
        np.testing.assert_allclose(var[:, act], ref_var, rtol=1e-8, atol=1e-12)
    cond = g.condition(np.arange(5), np.r_[xt[0], 1.0]).to_mvn()
    np.testing.assert_allclose(var[0, 1], cond.covariance[0, 0], rtol=1e-7)


def test_fast_path_matches_reference_per_action():
    x, a, y = simple_data(1200, seed=4)
    q = GMRQFunction(3, 4, max_components=3, mode="per_action", seed=0).fit(x, a, y)
    mean, var = q.predict(x[:100])
    for act, mix in enumerate(q.mixtures_):
        ref_mean, ref_var = G.gmr_predict(mix, x[:100])
        np.testing.assert_allclose(mean[:, act], ref_mean, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(var[:, act], ref_var, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("mode", MODES)
def test_predict_and_predict_actions_agree(mode):
    x, a, y = simple_data(800, seed=5)
    q = GMRQFunction(3, 4, max_components=3, mode=mode, seed=0).fit(x, a, y)
    mean, var = q.predict(x)
    m2, v2 = q.predict_actions(x, a)
    np.testing.assert_allclose(m2, mean[np.arange(len(a)), a], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(v2, var[np.arange(len(a)), a], rtol=1e-12, atol=1e-14)


@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning",
                            "ignore:invalid value:RuntimeWarning")
def test_far_away_inputs_do_not_give_nan():
    rng = np.random.default_rng(3)
    mix = random_mixture(rng, 3, 4)
    X = np.array([[1e6, -1e6, 1e6], [1e12, 0, 0], [-1e8, 1e8, 3.0]])
    mean, var = G.gmr_predict(mix, X)
    assert np.all(np.isfinite(mean)) and np.all(var > 0)
    x, a, y = simple_data(300)
    for mode in MODES:
        q = GMRQFunction(3, 4, mode=mode, seed=0).fit(x, a, y)
        assert_sane(*q.predict(np.array([[1e6, -1e6, 1e6], [1e200, 0.0, -1e200]])), (2, 4))


def test_gmrqfunction_bic_k1_on_linear_gaussian_and_k_gt_1_on_clusters():
    rng = np.random.default_rng(7)
    x = rng.normal(size=(1500, 2))
    a = rng.integers(0, 2, 1500)
    y = x @ [1.0, -2.0] + a + 0.1 * rng.normal(size=1500)
    q = GMRQFunction(2, 2, mode="joint", seed=0).fit(x, a, y)
    # (s, a, Q) is not Gaussian (a is binary) but (s, Q) per action is
    qp = GMRQFunction(2, 2, mode="per_action", seed=0).fit(x, a, y)
    assert list(qp.n_components_) == [1, 1]
    assert q.n_components_ >= 1
    centres = np.array([[0, 0], [5, 5], [-5, 5]])
    comp = rng.integers(0, 3, 1500)
    xc = centres[comp] + 0.3 * rng.normal(size=(1500, 2))
    qc = GMRQFunction(2, 2, mode="per_action", seed=0).fit(xc, a, comp + 0.1 * a)
    assert np.all(qc.n_components_ > 1)


@pytest.mark.parametrize("mode", MODES)
def test_gmr_fits_a_simple_q_function(mode):
    x, a, y = simple_data(3000, seed=8)
    q = GMRQFunction(3, 4, max_components=5, mode=mode, seed=0).fit(x, a, y)
    xt, at, _ = simple_data(1000, seed=9)
    mean, var = q.predict_actions(xt, at)
    truth = simple_q(xt, at)
    rmse = np.sqrt(np.mean((mean - truth) ** 2))
    assert rmse < 0.5 * truth.std()
    assert q.is_fitted and q.n_samples_fitted == 3000
    assert q.samples_per_action_.sum() == 3000


@pytest.mark.parametrize("mode", MODES)
def test_gmr_deterministic(mode):
    x, a, y = simple_data(600, seed=10)
    xt = simple_data(50, seed=11)[0]
    q1 = GMRQFunction(3, 4, mode=mode, seed=123).fit(x, a, y)
    q2 = GMRQFunction(3, 4, mode=mode, seed=123).fit(x, a, y)
    for r1, r2 in zip(q1.predict(xt), q2.predict(xt)):
        np.testing.assert_array_equal(r1, r2)
    # refitting the same object from scratch gives the same answers again
    q1.fit(x[:100], a[:100], y[:100]).fit(x, a, y)
    for r1, r2 in zip(q1.predict(xt), q2.predict(xt)):
        np.testing.assert_array_equal(r1, r2)


@pytest.mark.parametrize("mode", MODES)
def test_gmr_pickle_round_trip(mode):
    x, a, y = simple_data(500, seed=12)
    q = GMRQFunction(3, 4, mode=mode, seed=0).fit(x, a, y)
    q2 = pickle.loads(pickle.dumps(q))
    for r1, r2 in zip(q.predict(x[:30]), q2.predict(x[:30])):
        np.testing.assert_array_equal(r1, r2)
    np.testing.assert_array_equal(q.predict_actions(x[:30], a[:30])[0],
                                  q2.predict_actions(x[:30], a[:30])[0])
    assert pickle.loads(pickle.dumps(GMRQFunction(3, 4))).predict(x[:1])[0].sum() == 0


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("case", list(degenerate_cases()))
def test_gmr_degenerate_data_never_nan(mode, case):
    x, a, y = degenerate_cases()[case]
    q = GMRQFunction(3, 4, max_components=5, mode=mode, seed=0).fit(x, a, y)
    assert q.is_fitted
    rng = np.random.default_rng(0)
    probe = np.vstack([x[:5], x[:1] + rng.normal(size=(3, 3)), np.full((1, 3), 1e4)])
    assert_sane(*q.predict(probe), (probe.shape[0], 4))
    assert_sane(*q.predict_actions(probe, np.arange(probe.shape[0]) % 4), (probe.shape[0],))
    if case == "constant_q":
        np.testing.assert_allclose(q.predict(x[:5])[0], 3.25, atol=1e-6)
    if case == "identical_samples":
        mean, var = q.predict_actions(x[:1], [0])
        np.testing.assert_allclose(mean, 1.0, atol=1e-6)


def test_unseen_action_per_action_mode_returns_prior():
    x, a, y = simple_data(300, seed=14)
    a = np.where(a == 2, 1, a)  # action 2 never taken
    q = GMRQFunction(3, 4, mode="per_action", seed=0, prior_variance=4.0).fit(x, a, y)
    assert q.n_components_[2] == 0 and q.mixtures_[2] is None
    mean, var = q.predict(x[:10])
    np.testing.assert_array_equal(mean[:, 2], 0.0)
    np.testing.assert_array_equal(var[:, 2], 4.0)
    m, v = q.predict_actions(x[:3], [2, 2, 0])
    assert m[0] == 0.0 and v[0] == 4.0 and v[2] != 4.0
    assert_sane(mean, var, (10, 4))


def test_mixture_diagnostics_are_raw_units():
    x, a, y = simple_data(500, seed=15)
    y = y * 100 + 50
    q = GMRQFunction(3, 4, max_components=1, mode="joint", seed=0).fit(x, a, y)
    mix = q.mixture_
    assert mix.n_dims == 5
    np.testing.assert_allclose(mix.means[0], np.r_[x.mean(0), a.mean(), y.mean()], rtol=1e-9)
    np.testing.assert_allclose(mix.covariances[0][-1, -1], y.var() + 1e-4 * y.var(), rtol=1e-6)
    assert isinstance(q.bic_, dict) and q.fit_seconds_ > 0
    with pytest.raises(AttributeError):
        GMRQFunction(3, 4, mode="per_action").fit(x, a, y).mixture_


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    data=hnp.arrays(np.float64, st.tuples(st.integers(1, 25), st.just(3)),
                    elements=st.floats(-1e3, 1e3, allow_nan=False, width=64)),
    acts=st.lists(st.integers(0, 2), min_size=25, max_size=25),
    mode=st.sampled_from(MODES),
    round_to=st.sampled_from([None, 0]),
)
def test_gmr_never_nan_property(data, acts, mode, round_to):
    if round_to is not None:  # many duplicate values
        data = np.round(data, round_to)
    n = data.shape[0]
    x, y = data[:, :2], data[:, 2]
    q = GMRQFunction(2, 3, max_components=4, mode=mode, seed=0).fit(x, np.array(acts[:n]), y)
    probe = np.vstack([x, np.zeros((1, 2)), np.full((1, 2), 1e5)])
    assert_sane(*q.predict(probe), (probe.shape[0], 3))


def test_fit_does_not_leave_thread_limits_changed():
    from threadpoolctl import threadpool_info

    before = [i["num_threads"] for i in threadpool_info()]
    GMRQFunction(3, 4, seed=0).fit(*simple_data(200))
    assert [i["num_threads"] for i in threadpool_info()] == before



# ------------------------------------------------------------------------------------------
# Incremental refits: warm_start, reselect_every, reselect_growth, max_fit_samples
# ------------------------------------------------------------------------------------------


def clustered_data(n, seed=0, shift=0.0):
    """Three well-separated clusters in (s, Q) for every action: the held-out BIC picks K = 3
    from ~100 samples per mixture on, so scratch and kept-K fits have the same K."""
    rng = np.random.default_rng(seed)
    centres = np.array([[-3.0, 0.0, 1.0], [0.0, 3.0, -1.0], [3.0, -2.0, 0.0]]) + shift
    c = rng.integers(0, 3, n)
    x = centres[c] + 0.3 * rng.normal(size=(n, 3))
    a = rng.integers(0, 4, n)
    y = np.array([0.0, 2.0, 4.0])[c] + 0.3 * a + 0.5 * x[:, 0] + 0.1 * rng.normal(size=n)
    return x, a, y


def predictive_ll(q, x, a, y):
    mean, var = q.predict_actions(x, a)
    return float(np.mean(-0.5 * np.log(2 * np.pi * var) - 0.5 * (mean - y) ** 2 / var))


def density_ll(q, x, a, y):
    """Held-out log-likelihood of the fitted densities (raw units, so comparable across fits)."""
    if q.mode == "joint":
        return float(G.log_likelihood(q.mixture_, np.column_stack([x, a, y])).mean())
    total = 0.0
    for act, mix in enumerate(q.mixtures_):
        rows = a == act
        total += G.log_likelihood(mix, np.column_stack([x[rows], y[rows]])).sum()
    return float(total / x.shape[0])


def _grow(qs, x, a, y, sizes):
    for n in sizes:
        for q in qs:
            q.fit(x[:n], a[:n], y[:n])


def test_previous_mixture_is_mapped_into_the_new_standardisation():
    x, a, y = clustered_data(400, seed=1)
    q = GMRQFunction(3, 4, mode="per_action", seed=0, warm_start=True).fit(x, a, y)
    raw = q.mixtures_
    old = dict(q._scaling)
    x2, a2, y2 = clustered_data(1000, seed=2, shift=1.5)
    s_mean, s_std = x2.mean(0), x2.std(0)
    q._scaling = dict(s_mean=s_mean, s_std=s_std, q_mean=y2.mean(), q_std=y2.std())
    for act in range(4):
        mapped = q._previous(old, act, False)
        back = mapped.affine(np.r_[s_std, y2.std()], np.r_[s_mean, y2.mean()])
        np.testing.assert_allclose(back.means, raw[act].means, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(back.covariances, raw[act].covariances, rtol=1e-10,
                                   atol=1e-10)


@pytest.mark.parametrize("mode", MODES)
def test_warm_start_matches_scratch_on_growing_data(mode):
    x, a, y = clustered_data(3000, seed=3)
    xt, at, yt = clustered_data(2000, seed=4)
    scratch = GMRQFunction(3, 4, max_components=5, mode=mode, seed=0)
    # K from the first fit only: every later fit is EM from the previous mixture
    warm = GMRQFunction(3, 4, max_components=5, mode=mode, seed=0, warm_start=True,
                        reselect_every=0, reselect_growth=0)
    _grow([scratch, warm], x, a, y, [600, 900, 1400, 2000, 3000])
    assert all(sel.how == "warm" for sel in warm.selection_)
    assert np.array_equal(np.ravel(warm.n_components_), np.ravel(scratch.n_components_))
    assert abs(density_ll(warm, xt, at, yt) - density_ll(scratch, xt, at, yt)) < 0.02
    assert abs(predictive_ll(warm, xt, at, yt) - predictive_ll(scratch, xt, at, yt)) < 0.02
    # and it is cheap: a few EM iterations from the previous solution
    assert max(sel.n_iter for sel in warm.selection_) <= 30


def test_warm_start_survives_a_moving_standardisation():
    """The data's location and scale drift (the column means/stds change a lot between fits):
    the mapped warm start must still land where a fresh fit does."""
    x, a, y = clustered_data(1500, seed=5)
    x2, a2, y2 = clustered_data(1500, seed=6, shift=4.0)
    x2, y2 = x2 * 3.0, y2 * 10.0 - 5.0
    X, A, Y = np.vstack([x, x2]), np.r_[a, a2], np.r_[y, y2]
    warm = GMRQFunction(3, 4, mode="per_action", seed=0, warm_start=True, reselect_every=0,
                        reselect_growth=0, max_components=6)
    warm.fit(X[:2000], A[:2000], Y[:2000]).fit(X, A, Y)
    scratch = GMRQFunction(3, 4, mode="per_action", seed=0, max_components=6).fit(X, A, Y)
    assert [s.how for s in warm.selection_] == ["warm"] * 4
    assert np.array_equal(warm.n_components_, scratch.n_components_)
    assert abs(density_ll(warm, X, A, Y) - density_ll(scratch, X, A, Y)) < 0.05


def test_reselect_every_schedule():
    x, a, y = clustered_data(2000, seed=7)
    q = GMRQFunction(3, 4, mode="per_action", seed=0, reselect_every=3)
    hows = []
    for n in (400, 600, 800, 1000, 1200, 1400, 1600):
        q.fit(x[:n], a[:n], y[:n])
        hows.append({s.how for s in q.selection_})
    assert hows == [{"bic"}, {"kept_k"}, {"kept_k"}, {"bic"}, {"kept_k"}, {"kept_k"}, {"bic"}]
    qw = GMRQFunction(3, 4, mode="per_action", seed=0, reselect_every=3, warm_start=True)
    for n in (400, 600, 800, 1000):
        qw.fit(x[:n], a[:n], y[:n])
    assert {s.how for s in qw.selection_} == {"bic"}
    qw.fit(x[:1100], a[:1100], y[:1100])
    assert {s.how for s in qw.selection_} == {"warm"}
    # kept-K fits report the last selection's BIC table
    assert qw.bic_[0] and all(np.isfinite(list(b.values())).any() for b in qw.bic_)


def test_reselect_growth_default_with_warm_start():
    x, a, y = clustered_data(2000, seed=8)
    q = GMRQFunction(3, 4, mode="joint", seed=0, warm_start=True)  # growth 2.0 by default
    q.fit(x[:500], a[:500], y[:500])
    assert q.selection_[0].how == "bic"
    q.fit(x[:900], a[:900], y[:900])
    assert q.selection_[0].how == "warm"
    q.fit(x[:1000], a[:1000], y[:1000])   # 2x the 500 of the last selection
    assert q.selection_[0].how == "bic"
    q.fit(x[:1900], a[:1900], y[:1900])
    assert q.selection_[0].how == "warm"


def test_unseen_action_then_seen_is_selected_not_warm_started():
    x, a, y = clustered_data(1200, seed=9)
    a0 = np.where(a == 3, 2, a)
    q = GMRQFunction(3, 4, mode="per_action", seed=0, warm_start=True, reselect_every=0)
    q.fit(x[:600], a0[:600], y[:600])
    assert q.selection_[3] is None
    q.fit(x, a, y)
    assert q.selection_[3].how == "bic" and q.selection_[0].how == "warm"
    assert_sane(*q.predict(x[:10]), (10, 4))


@pytest.mark.parametrize("mode", MODES)
def test_max_fit_samples_subsamples_and_stays_accurate(mode):
    x, a, y = clustered_data(4000, seed=10)
    xt, at, yt = clustered_data(2000, seed=11)
    full = GMRQFunction(3, 4, mode=mode, seed=0).fit(x, a, y)
    cap = GMRQFunction(3, 4, mode=mode, seed=0, max_fit_samples=600).fit(x, a, y)
    for sel in cap.selection_:
        assert sel.n_train + sel.n_test == 600
    assert cap.n_samples_fitted == 4000 and cap.samples_per_action_.sum() == 4000
    assert abs(predictive_ll(cap, xt, at, yt) - predictive_ll(full, xt, at, yt)) < 0.1
    # below the cap nothing changes: bit-identical to the default
    small = GMRQFunction(3, 4, mode=mode, seed=0, max_fit_samples=10_000).fit(x, a, y)
    for r1, r2 in zip(small.predict(xt[:50]), full.predict(xt[:50])):
        np.testing.assert_array_equal(r1, r2)


INCREMENTAL = {
    "warm": dict(warm_start=True),
    "warm_every2": dict(warm_start=True, reselect_every=2),
    "kept_k_every3": dict(reselect_every=3),
    "cap": dict(max_fit_samples=300),
    "warm_cap": dict(warm_start=True, max_fit_samples=300),
}


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("opt", list(INCREMENTAL))
def test_incremental_options_deterministic_and_pickle_mid_run(mode, opt):
    x, a, y = clustered_data(1500, seed=12)
    sizes = [300, 500, 800, 1100, 1500]
    q1 = GMRQFunction(3, 4, mode=mode, seed=5, **INCREMENTAL[opt])
    q2 = GMRQFunction(3, 4, mode=mode, seed=5, **INCREMENTAL[opt])
    _grow([q1, q2], x, a, y, sizes[:3])
    q3 = pickle.loads(pickle.dumps(q2))      # the state for the next warm start pickles too
    _grow([q1, q2, q3], x, a, y, sizes[3:])
    for other in (q2, q3):
        for r1, r2 in zip(q1.predict(x[:40]), other.predict(x[:40])):
            np.testing.assert_array_equal(r1, r2)
    assert [None if s is None else s.how for s in q1.selection_] == \
        [None if s is None else s.how for s in q3.selection_]


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("opt", list(INCREMENTAL))
def test_incremental_options_on_degenerate_data_never_crash(mode, opt):
    x, a, y = simple_data(400, seed=13)
    rng = np.random.default_rng(0)
    q = GMRQFunction(3, 4, max_components=5, mode=mode, seed=0, **INCREMENTAL[opt])
    q.fit(x, a, y)
    for case, (xd, ad, yd) in degenerate_cases().items():
        for i, data in enumerate(((xd, ad, yd),
                                  (np.vstack([x, xd]), np.r_[a, ad], np.r_[y, yd]))):
            q.fit(*data)
            probe = np.vstack([data[0][:5], data[0][:1] + rng.normal(size=(3, 3)),
                               np.full((1, 3), 1e4)])
            assert_sane(*q.predict(probe), (probe.shape[0], 4))
            assert_sane(*q.predict_actions(probe, np.arange(probe.shape[0]) % 4),
                        (probe.shape[0],))
            if case == "constant_q" and i == 0:
                np.testing.assert_allclose(q.predict(xd[:5])[0], 3.25, atol=1e-6)


def test_default_is_the_paper_from_scratch_refit():
    q = GMRQFunction(3, 4)
    assert q._effective_schedule() == (1, 0.0) and not q.warm_start
    assert q.max_fit_samples is None
    x, a, y = clustered_data(800, seed=14)
    q.fit(x[:400], a[:400], y[:400]).fit(x, a, y)
    assert {s.how for s in q.selection_} == {"bic"}
    fresh = GMRQFunction(3, 4).fit(x, a, y)
    assert q.n_components_.tolist() == fresh.n_components_.tolist()


def test_a_state_without_the_incremental_options_is_refused():
    """Objects saved before the incremental options existed loaded through class-level defaults
    (one ``_selected_at`` list shared by every instance among them); a state without them is now
    refused, naming what it lacks, instead of silently defaulted."""
    x, a, y = clustered_data(500, seed=15)
    q = GMRQFunction(3, 4, seed=0).fit(x, a, y)
    state = q.state_dict()
    for k in ("warm_start", "reselect_every", "reselect_growth", "max_fit_samples",
              "_n_fits", "_selected_at"):
        state.pop(k)
    with pytest.raises(ValueError, match=r"it lacks \['_n_fits', '_selected_at', 'max_fit_samples', "
                                         r"'reselect_every', 'reselect_growth', 'warm_start'\]"):
        GMRQFunction(3, 4).load_state_dict(state)


@pytest.mark.parametrize("setting, saved", [("fit_threads", None), ("fit_threads", 2), ("min_split_samples", 10)])
def test_a_version_1_state_with_another_value_of_a_removed_setting_is_refused(setting, saved):
    """Version 1 held fit_threads and min_split_samples; with their now-fixed values (1, 20) it loads
    as saved (tests/test_q_function_base.py), with another one it would fit differently here."""
    q = GMRQFunction(3, 4, seed=0).fit(*simple_data(200))
    state = {k: v for k, v in q.state_dict().items() if k != "state_version"}
    state.update(fit_threads=1, min_split_samples=20)
    state[setting] = saved
    with pytest.raises(ValueError, match=rf"version 1 saved with {setting}={saved!r}: "
                                         rf"version 2 has no {setting} and always uses"):
        GMRQFunction(3, 4).load_state_dict(state)


def test_incremental_constructor_validation():
    for kwargs, name in ((dict(reselect_every=-1), "reselect_every"),
                         (dict(reselect_every=1.5), "reselect_every"),
                         (dict(reselect_growth=1.0), "reselect_growth"),
                         (dict(reselect_growth=-2.0), "reselect_growth"),
                         (dict(max_fit_samples=1), "max_fit_samples"),
                         (dict(max_fit_samples=True), "max_fit_samples")):
        with pytest.raises(ValueError, match=name):
            GMRQFunction(3, 4, **kwargs)


def test_em_compiled_fits_the_numpy_loops_model_to_rounding():
    """``em="compiled"``: the same K per action and predictions equal to rounding; a state saved
    before the setting existed loads with the numpy loop (what fitted it); other values refused."""
    x, a, y = clustered_data(800, seed=16)
    ours = GMRQFunction(3, 4, seed=0).fit(x, a, y)
    fast = GMRQFunction(3, 4, seed=0, em="compiled").fit(x, a, y)
    assert ours.n_components_.tolist() == fast.n_components_.tolist()
    for p, q in zip(ours.predict(x), fast.predict(x)):
        np.testing.assert_allclose(q, p, rtol=1e-8, atol=1e-10)
    state = ours.state_dict()
    del state["em"]
    fresh = GMRQFunction(3, 4)
    fresh.load_state_dict(state)
    assert fresh.em == "numpy"
    with pytest.raises(ValueError, match="em must be one of"):
        GMRQFunction(3, 4, em="numba")


def test_a_state_with_an_unknown_em_loop_is_refused_by_name():
    q = GMRQFunction(n_features=2, n_actions=2, seed=0)
    x, a, y = np.random.default_rng(0).normal(size=(40, 2)), np.arange(40) % 2, np.linspace(0, 1, 40)
    q.fit(x, a, y)
    state = q.state_dict()
    with pytest.raises(ValueError, match="em must be one of"):
        GMRQFunction(n_features=2, n_actions=2, seed=0).load_state_dict({**state, "em": "os.system"})
    GMRQFunction(n_features=2, n_actions=2, seed=0).load_state_dict(state)  # the saved one still loads
