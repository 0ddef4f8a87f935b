"""Tests of qcp_agents.gmr, the pure Gaussian-mixture math (conditionals, likelihood, the held-out
BIC selection, EM from a given start)."""

from __future__ import annotations

import numpy as np
import pytest
from q_function_data import random_mixture, random_spd

from qcp_agents import gmr as G


def test_single_gaussian_conditional_matches_closed_form():
    rng = np.random.default_rng(0)
    d = 6
    mu = rng.normal(size=d)
    S = random_spd(rng, d)
    mix = G.Mixture(np.ones(1), mu[None], S[None])
    X = rng.normal(size=(50, d - 1)) * 3
    mean, var = G.gmr_predict(mix, X)
    Sxx, Sxy, Syy = S[:-1, :-1], S[:-1, -1], S[-1, -1]
    expected = mu[-1] + (X - mu[:-1]) @ np.linalg.solve(Sxx, Sxy)
    expected_var = Syy - Sxy @ np.linalg.solve(Sxx, Sxy)
    np.testing.assert_allclose(mean, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(var, expected_var, rtol=1e-12)


def test_gmr_matches_gmr_package_mean_and_variance():
    gmr = pytest.importorskip("gmr")
    rng = np.random.default_rng(1)
    k, d = 4, 5
    mix = random_mixture(rng, k, d)
    g = gmr.GMM(n_components=k, priors=mix.weights, means=mix.means, covariances=mix.covariances)
    X = rng.normal(0, 2, (40, d - 1))
    mean, var = G.gmr_predict(mix, X)
    np.testing.assert_allclose(mean, g.predict(np.arange(d - 1), X)[:, 0], rtol=1e-9, atol=1e-9)
    for i in range(0, 40, 7):  # variance: gmr's conditional mixture collapsed to one Gaussian
        cond = g.condition(np.arange(d - 1), X[i]).to_mvn()
        np.testing.assert_allclose(mean[i], cond.mean[0], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(var[i], cond.covariance[0, 0], rtol=1e-8, atol=1e-10)


def test_log_likelihood_matches_scipy():
    from scipy.stats import multivariate_normal

    rng = np.random.default_rng(4)
    mix = random_mixture(rng, 3, 3)
    X = rng.normal(size=(20, 3))
    dens = sum(w * multivariate_normal(m, c).pdf(X)
               for w, m, c in zip(mix.weights, mix.means, mix.covariances))
    np.testing.assert_allclose(G.log_likelihood(mix, X), np.log(dens), rtol=1e-10)


def test_bic_picks_one_component_on_gaussian_data():
    rng = np.random.default_rng(5)
    X = rng.multivariate_normal(np.zeros(3), random_spd(rng, 3), size=2000)
    sel = G.fit_gmm_bic(X, max_components=5, seed=0)
    assert sel.n_components == 1
    assert sel.held_out and sel.refit and sel.n_test == 500
    assert set(sel.bic) == {1, 2, 3, 4, 5}


def test_bic_picks_several_components_on_multimodal_data():
    rng = np.random.default_rng(6)
    centres = np.array([[0, 0, 0], [6, 0, 0], [0, 6, 6]], dtype=float)
    X = centres[rng.integers(0, 3, 2000)] + rng.normal(0, 0.5, (2000, 3))
    sel = G.fit_gmm_bic(X, max_components=5, seed=0)
    assert sel.n_components == 3
    assert min(sel.bic, key=sel.bic.get) == 3


def test_em_from_matches_sklearn_em_with_the_same_initialisation():
    from sklearn.mixture import GaussianMixture

    rng = np.random.default_rng(0)
    X = np.vstack([rng.normal(m, 1.0, (300, 3)) for m in (-3.0, 0.0, 3.0)])
    init = random_mixture(rng, 3, 3)
    ours, n_iter = G.em_from(X, init, reg_covar=1e-4, max_iter=7, tol=1e-12)
    gm = GaussianMixture(3, covariance_type="full", reg_covar=1e-4, max_iter=7, tol=1e-12,
                         weights_init=init.weights, means_init=init.means,
                         precisions_init=np.linalg.inv(init.covariances), random_state=0)
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm.fit(X)
    assert n_iter == 7
    np.testing.assert_allclose(ours.weights, gm.weights_, rtol=1e-8)
    np.testing.assert_allclose(ours.means, gm.means_, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(ours.covariances, gm.covariances_, rtol=1e-7, atol=1e-10)


@pytest.mark.parametrize("warm", [False, True])
def test_em_is_scikit_learns_gaussian_mixture_fit(warm):
    """``_em`` (the k-means start and the loop of :func:`em_from`, without scikit-learn's per-call
    work) gives ``GaussianMixture(covariance_type="full", n_init=1).fit``'s mixture for every K of
    the BIC selection, from scratch and warm-started, to float rounding."""
    import warnings

    from sklearn.mixture import GaussianMixture

    rng = np.random.default_rng(11)
    centres = np.array([[0, 0, 0, 0], [4, 0, 1, 0], [0, 4, 0, 2]], dtype=float)
    X = centres[rng.integers(0, 3, 400)] + rng.normal(0, 0.7, (400, 4))
    X[:40] = X[0]  # repeated rows, as a planner's dataset has
    for k in range(1, 6):
        init = G._em(X[:300], k, 1e-6, 5, 100, 1e-3) if warm else None
        ours = G._em(X, k, 1e-6, 5, 100, 1e-3, init=init)
        kwargs = {} if init is None else dict(weights_init=init.weights, means_init=init.means,
                                              precisions_init=np.linalg.inv(init.covariances))
        gm = GaussianMixture(k, covariance_type="full", reg_covar=1e-6, max_iter=100, tol=1e-3, n_init=1,
                             init_params="kmeans", random_state=5, **kwargs)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            gm.fit(X)
        np.testing.assert_allclose(ours.weights, gm.weights_, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(ours.means, gm.means_, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(ours.covariances, gm.covariances_, rtol=1e-6, atol=1e-9)


def _planner_like(rng, n=600, d=5):
    centres = rng.normal(0, 3, (4, d))
    X = centres[rng.integers(0, 4, n)] + rng.normal(0, 0.6, (n, d))
    X[: n // 10] = X[0]                       # repeated rows, as a planner's dataset has
    X[n // 10: n // 5, 1] = 0.25              # a column that is often one value
    return X


def test_kmeans_stage_labels_are_sklearns():
    """:class:`KMeansStage` (the data staged once, then scikit-learn's k-means++ and Lloyd called
    directly) gives ``KMeans(n_clusters, n_init=1, random_state=seed).fit(X).labels_`` to the bit,
    for every K of a selection on one staged dataset, seeded and unseeded (the global RNG)."""
    import warnings

    from sklearn.cluster import KMeans

    rng = np.random.default_rng(21)
    for X in (_planner_like(rng), rng.normal(size=(37, 3)), np.round(rng.normal(size=(300, 4)), 1)):
        stage = G.KMeansStage(X)
        for k in range(2, 7):
            for seed in (0, 123456789, None):
                if seed is None:
                    np.random.seed(k)
                ours = stage.labels(k, seed)
                if seed is None:
                    np.random.seed(k)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    theirs = KMeans(n_clusters=k, n_init=1, random_state=seed).fit(X).labels_
                assert np.array_equal(ours, theirs), (X.shape, k, seed)
    with pytest.raises(ValueError):
        G.KMeansStage(np.zeros((3, 2)) + np.arange(3)[:, None]).labels(4, 0)


def test_em_from_a_staged_kmeans_equals_the_public_kmeans_path_to_the_bit():
    """A refit's parameters: ``_em`` from the staged k-means equals ``_em`` from scikit-learn's
    public ``KMeans`` (``KMeansStage(direct=False)``, what every K ran before), every array to the
    bit, for every K; and the selection's distinct-row count equals the full count."""
    rng = np.random.default_rng(22)
    X = _planner_like(rng, 800, 6)
    direct, public = G.KMeansStage(X), G.KMeansStage(X, direct=False)
    for k in range(1, 7):
        a = G._em(X, k, 1e-4, 77, 100, 1e-3, stage=direct)
        b = G._em(X, k, 1e-4, 77, 100, 1e-3, stage=public)
        c = G._em(X, k, 1e-4, 77, 100, 1e-3)       # a stage of its own
        for m in (b, c):
            assert np.array_equal(a.weights, m.weights) and np.array_equal(a.means, m.means)
            assert np.array_equal(a.covariances, m.covariances)
    for data in (X, np.repeat(X[:3], 50, axis=0), X[:10]):
        for upto in (1, 3, 6):
            assert G._n_distinct_rows(data, upto) == G._count_distinct(data, upto) == min(
                upto, np.unique(data, axis=0).shape[0])


@pytest.mark.skipif(G._em_kernel is None, reason="numba is not installed")
def test_compiled_em_equals_the_numpy_loop_to_rounding():
    """``em_from(compiled=True)``: the same updates and stopping rule as the numpy loop, so the same
    iterations and the parameters to float rounding (not to the bit), for every K, from the k-means
    start and from a warm start; and the same failures."""
    rng = np.random.default_rng(23)
    X = _planner_like(rng, 900, 6)
    for k in range(1, 7):
        for init in (G._em(X, k, 1e-4, 3, 1, 1e-3), G._em(X[:500], k, 1e-4, 3, 100, 1e-3)):
            a, ia = G.em_from(X, init, 1e-4, 100, 1e-3)
            b, ib = G.em_from(X, init, 1e-4, 100, 1e-3, compiled=True)
            assert ia == ib
            np.testing.assert_allclose(b.weights, a.weights, rtol=1e-10, atol=1e-13)
            np.testing.assert_allclose(b.means, a.means, rtol=1e-10, atol=1e-11)
            np.testing.assert_allclose(b.covariances, a.covariances, rtol=1e-9, atol=1e-11)
            assert np.array_equal(b.covariances, b.covariances.transpose(0, 2, 1))
    a = G.fit_gmm_bic(X, max_components=6, reg_covar=1e-4, seed=4)
    b = G.fit_gmm_bic(X, max_components=6, reg_covar=1e-4, seed=4, compiled=True)
    assert a.n_components == b.n_components and set(a.bic) == set(b.bic)
    for k in a.bic:
        assert b.bic[k] == pytest.approx(a.bic[k], rel=1e-9, abs=1e-9)
    bad = G.Mixture(np.ones(1), np.zeros((1, 2)), -np.eye(2)[None])   # not positive definite
    for compiled in (False, True):
        with pytest.raises(np.linalg.LinAlgError):
            G.em_from(rng.normal(size=(50, 2)), bad, compiled=compiled)
