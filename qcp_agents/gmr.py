"""Gaussian-mixture math behind Q-CP's Q-function (paper Sec. III-A, Eqs. 2-7).

Pure numpy/scipy/scikit-learn, no Q-learning knowledge:

* :class:`Mixture` -- the parameters ``Theta = {pi_k, mu_k, Sigma_k}`` (Eqs. 2-3).
* :func:`fit_gmm_bic` -- EM with k-means initialisation, the number of components chosen by the
  Bayesian Information Criterion computed on a held-out portion of the data, then (by default)
  one warm-started refit of the chosen model on all the data.
* :func:`em_from` -- EM started from a given mixture (no k-means): the warm-started refit that
  :class:`qcp_agents.q_functions.GMRQFunction` uses between BIC selections (``warm_start=True``).
* :func:`gmr_tables` -- precomputes, per component, the affine map from an arbitrary affine
  encoding of the inputs to (a) the whitened input ``L_k^-1 (x - mu_k^x)`` (whose squared norm is
  the Mahalanobis distance in the marginal density of Eq. 7) and (b) the conditional mean
  ``mu_k(y|x)`` (Eq. 5), plus the constant conditional variance ``sigma_k^2(y|x)`` (Eq. 6) and the
  log normaliser ``log pi_k - 0.5 log|2 pi Sigma_k^xx|``.
* :func:`gmr_combine` -- from those per-component quantities, the responsibilities ``beta_k``
  (Eq. 7, in log space) and the mixture's conditional mean and variance (Eq. 4).
* :func:`gmr_predict` -- the straightforward reference: conditional mean and variance of the last
  dimension of a mixture given the others.
* :func:`action_factored_tables` -- the same for a mixture over (state, action, y) with few
  discrete action values: the state-dependent work is shared by all actions of a state.

The output is always the *last* dimension of the mixture; every other dimension is an input.
"""

from __future__ import annotations

import math
import numbers
import threading
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_triangular

__all__ = [
    "Mixture",
    "BICSelection",
    "GMRTables",
    "fit_gmm_bic",
    "em_from",
    "single_gaussian",
    "n_parameters",
    "log_likelihood",
    "gmr_tables",
    "gmr_combine",
    "gmr_predict",
    "ActionFactoredTables",
    "action_factored_tables",
]

_LOG_2PI = math.log(2.0 * math.pi)
#: log-weight given to padding components (finite, so that max/exp never see inf - inf).
PAD_LOG_WEIGHT = -1e300


@dataclass
class Mixture:
    """Parameters of a Gaussian mixture with full covariances.

    :param weights: ``(K,)`` priors ``pi_k``, summing to one.
    :param means: ``(K, D)`` means ``mu_k``.
    :param covariances: ``(K, D, D)`` symmetric positive definite ``Sigma_k``.
    """

    weights: np.ndarray
    means: np.ndarray
    covariances: np.ndarray

    def __post_init__(self) -> None:
        self.weights = np.asarray(self.weights, dtype=np.float64).reshape(-1)
        self.means = np.asarray(self.means, dtype=np.float64)
        self.covariances = np.asarray(self.covariances, dtype=np.float64)
        k = self.weights.shape[0]
        if self.means.ndim != 2 or self.means.shape[0] != k:
            raise ValueError(f"means must have shape (K={k}, D), got {self.means.shape}")
        d = self.means.shape[1]
        if self.covariances.shape != (k, d, d):
            raise ValueError(
                f"covariances must have shape (K={k}, D={d}, D={d}), got {self.covariances.shape}"
            )

    @property
    def n_components(self) -> int:
        return int(self.weights.shape[0])

    @property
    def n_dims(self) -> int:
        return int(self.means.shape[1])

    def affine(self, scale: np.ndarray, shift: np.ndarray) -> "Mixture":
        """The mixture of ``x * scale + shift`` (per-dimension scale) when ``x`` follows this one."""
        scale = np.asarray(scale, dtype=np.float64)
        shift = np.asarray(shift, dtype=np.float64)
        return Mixture(
            self.weights.copy(),
            self.means * scale + shift,
            self.covariances * scale[None, :, None] * scale[None, None, :],
        )


def n_parameters(n_components: int, n_dims: int) -> int:
    """Free parameters of a full-covariance mixture: means, covariances and K-1 weights."""
    return n_components * (n_dims + n_dims * (n_dims + 1) // 2) + n_components - 1


def single_gaussian(X: np.ndarray, reg_covar: float) -> Mixture:
    """Closed-form maximum-likelihood single Gaussian, ``reg_covar`` added to the diagonal.

    Never fails: one sample, constant or collinear columns all give a positive definite
    covariance thanks to the regulariser (and a further jitter if even that is not enough).
    """
    X = np.asarray(X, dtype=np.float64)
    d = X.shape[1]
    mean = X.mean(axis=0)
    diff = X - mean
    cov = diff.T @ diff / max(X.shape[0], 1)
    cov = 0.5 * (cov + cov.T) + reg_covar * np.eye(d)
    cov = _make_pd(cov, reg_covar)
    return Mixture(np.ones(1), mean[None, :], cov[None, :, :])


def _make_pd(cov: np.ndarray, reg_covar: float) -> np.ndarray:
    jitter = max(reg_covar, 1e-12)
    for _ in range(12):
        try:
            np.linalg.cholesky(cov)
            return cov
        except np.linalg.LinAlgError:
            cov = cov + jitter * np.eye(cov.shape[0])
            jitter *= 10.0
    return np.eye(cov.shape[0])  # pragma: no cover - unreachable for finite input


def log_likelihood(mixture: Mixture, X: np.ndarray) -> np.ndarray:
    """Per-sample log density ``log p(x; Theta)`` (Eq. 3), computed with log-sum-exp."""
    X = np.asarray(X, dtype=np.float64)
    out = _component_log_prob(X, mixture.weights, mixture.means, mixture.covariances)
    top = out.max(axis=1, keepdims=True)
    return (top + np.log(np.exp(out - top).sum(axis=1, keepdims=True)))[:, 0]


# --------------------------------------------------------------------------------------------
# Fitting with BIC model selection
# --------------------------------------------------------------------------------------------


@dataclass
class BICSelection:
    """Outcome of :func:`fit_gmm_bic`.

    :param mixture: the final mixture.
    :param n_components: the chosen K.
    :param bic: ``{K: BIC}`` for every candidate tried (``inf`` if EM failed for that K).
    :param n_train: samples EM was fitted on during selection.
    :param n_test: samples the BIC was evaluated on (``== n_train`` when no split was made).
    :param held_out: whether the BIC was computed on a held-out split.
    :param refit: whether the final mixture was refitted on all samples.
    :param fallback: ``""`` or a short reason why a simpler model than EM's was used.
    :param how: how the mixture was obtained: ``"bic"`` (the selection over K above),
        ``"warm"`` (EM from the previous fit's mixture at its K, :func:`em_from`) or ``"kept_k"``
        (k-means-initialised EM at the previous fit's K, no selection).
    :param n_iter: EM iterations of the final fit (0 when unknown, e.g. scikit-learn's).
    """

    mixture: Mixture
    n_components: int
    bic: dict = field(default_factory=dict)
    n_train: int = 0
    n_test: int = 0
    held_out: bool = False
    refit: bool = False
    fallback: str = ""
    how: str = "bic"
    n_iter: int = 0


def _n_distinct_rows(X: np.ndarray, upto: int) -> int:
    """Number of distinct rows of ``X``, counted only up to ``upto`` (cheap: O(N D upto)).

    The first ``4 * upto`` rows are counted first: a subset has no more distinct rows than the
    whole, so when they already hold ``upto`` the answer is ``upto`` without a pass over all N
    (the usual case; the count is the same integer either way)."""
    head = 4 * int(upto)
    if X.shape[0] > head and _count_distinct(X[:head], upto) >= upto:
        return int(upto)
    return _count_distinct(X, upto)


def _count_distinct(X: np.ndarray, upto: int) -> int:
    remaining = X
    count = 0
    while remaining.shape[0] and count < upto:
        same = np.all(remaining == remaining[0], axis=1)
        remaining = remaining[~same]
        count += 1
    return count


#: scikit-learn's k-means pieces as ``KMeans.fit`` calls them (None: not looked up yet; False:
#: this scikit-learn lacks one, the public ``KMeans`` is used)
_SKLEARN_KMEANS = None


def _sklearn_kmeans():
    global _SKLEARN_KMEANS
    if _SKLEARN_KMEANS is None:
        try:
            from sklearn.cluster import _kmeans as km
            from sklearn.utils import check_random_state
            from sklearn.utils._openmp_helpers import _openmp_effective_n_threads
            from sklearn.utils.extmath import row_norms

            _SKLEARN_KMEANS = (km._kmeans_plusplus, km._kmeans_single_lloyd, km._tolerance, row_norms,
                               check_random_state, _openmp_effective_n_threads)
        except ImportError:  # pragma: no cover - present in every scikit-learn >= 1.3
            _SKLEARN_KMEANS = False
    return _SKLEARN_KMEANS or None


_LOCAL = threading.local()


def _seeded(seed: int) -> np.random.RandomState:
    """``np.random.RandomState(seed)`` (what ``check_random_state(seed)`` gives ``KMeans``), as
    this thread's one ``RandomState`` re-seeded: the same state (``RandomState.seed`` is the legacy
    seeding ``RandomState(seed)`` does after drawing an entropy seed it then overwrites) in 3 us
    instead of 190 (the entropy draw), 50 times a refit. Valid until the next call in the thread."""
    state = getattr(_LOCAL, "random_state", None)
    if state is None:
        state = _LOCAL.random_state = np.random.RandomState(0)
    state.seed(seed)
    return state


class KMeansStage:
    """One dataset staged for ``KMeans(n_clusters, n_init=1, random_state=seed).fit(X).labels_``
    at every ``n_clusters`` of a selection.

    ``KMeans.fit`` validates and copies ``X``, computes the tolerance (``1e-4`` times the mean
    column variance), centres the copy on its column means, computes its squared row norms and
    unit sample weights, then runs k-means++ and one Lloyd run. The preparation depends on ``X``
    only, so it is done once here for all the K of a BIC selection; :meth:`labels` then calls
    the same two scikit-learn functions (``_kmeans_plusplus``, ``_kmeans_single_lloyd``) with the
    same arguments, so the labels are ``KMeans``'s to the bit
    (tests/test_gmr.py::test_kmeans_stage_labels_are_sklearns). With ``direct=False``, or a
    scikit-learn without those functions, :meth:`labels` is the public ``KMeans`` itself.
    """

    TOL = 1e-4       # KMeans's defaults
    MAX_ITER = 300

    def __init__(self, X: np.ndarray, direct: bool = True) -> None:
        self.X = X
        self._km = _sklearn_kmeans() if direct else None
        if self._km is None:
            return
        _, _, tolerance, row_norms, _, n_threads = self._km
        Xc = np.array(X, dtype=np.float64, order="C", copy=True)
        self._tol = tolerance(Xc, self.TOL)           # before centring, as KMeans computes it
        Xc -= Xc.mean(axis=0)
        self._Xc = Xc
        self._sq_norms = row_norms(Xc, squared=True)
        self._weights = np.ones(Xc.shape[0], dtype=np.float64)
        self._n_threads = n_threads()

    def labels(self, n_clusters: int, seed) -> np.ndarray:
        if self._km is None:
            import sklearn
            from sklearn.cluster import KMeans

            with warnings.catch_warnings(), sklearn.config_context(assume_finite=True,
                                                                    skip_parameter_validation=True):
                warnings.simplefilter("ignore")
                return KMeans(n_clusters=n_clusters, n_init=1, random_state=seed).fit(self.X).labels_
        plusplus, lloyd, _, _, check_random_state, _ = self._km
        if self._Xc.shape[0] < n_clusters:
            raise ValueError(f"n_samples={self._Xc.shape[0]} should be >= n_clusters={n_clusters}.")
        random_state = _seeded(seed) if isinstance(seed, numbers.Integral) else check_random_state(seed)
        centers, _ = plusplus(self._Xc, n_clusters, x_squared_norms=self._sq_norms,
                              sample_weight=self._weights, random_state=random_state)
        labels, _, _, _ = lloyd(self._Xc, self._weights, centers, max_iter=self.MAX_ITER, verbose=False,
                                tol=self._tol, n_threads=self._n_threads)
        return labels


def _em(X, n_components, reg_covar, seed, max_iter, tol, init=None, stage=None, compiled=False):
    """One EM run as scikit-learn's ``GaussianMixture(covariance_type="full", n_init=1,
    init_params="kmeans", random_state=seed).fit(X)`` runs it: started from the components of
    ``KMeans(n_clusters, n_init=1, random_state=seed)``'s labels (the same k-means, so the same
    start), or from ``init`` (a warm start, where scikit-learn's k-means is computed and discarded),
    then scikit-learn's loop in :func:`em_from`. The same fit up to float rounding, without
    scikit-learn's per-call work (validation, the k-means of a warm start, the one-cluster
    k-means of K = 1), which was most of a refit's time on the planners' small datasets.

    :param stage: ``X``'s :class:`KMeansStage` when several K are fitted on the same ``X`` (the
        k-means preparation done once); built here when None.
    :param compiled: :func:`em_from`'s compiled loop (equal to float rounding, not to the bit)."""
    X = np.asarray(X, dtype=np.float64)
    n = X.shape[0]
    if n < max(2, n_components) or n_components < 1:  # scikit-learn's checks
        raise ValueError(f"EM needs n_samples >= max(2, n_components), got {n} samples for {n_components}")
    if init is None:
        if n_components == 1:
            labels = np.zeros(n, dtype=np.int64)
        else:
            labels = (KMeansStage(X) if stage is None else stage).labels(n_components, seed)
        resp = np.zeros((n, n_components))
        resp[np.arange(n), labels] = 1.0
        nk = resp.sum(axis=0) + 10.0 * np.finfo(np.float64).eps
        means = (resp.T @ X) / nk[:, None]
        covs = np.empty((n_components, X.shape[1], X.shape[1]))
        for j in range(n_components):
            diff = X - means[j]
            covs[j] = (resp[:, j] * diff.T) @ diff / nk[j]
            covs[j].flat[:: X.shape[1] + 1] += reg_covar
        init = Mixture(nk / n, means, covs)
    mix, _ = em_from(X, init, reg_covar=reg_covar, max_iter=max_iter, tol=tol, compiled=compiled)
    return mix


def _component_log_prob(X: np.ndarray, weights, means, covariances) -> np.ndarray:
    """``log pi_k N(x; mu_k, Sigma_k)`` for every sample and component, ``(N, K)``.

    The precisions' Cholesky factors as scikit-learn uses them (``Sigma^-1 = P P^T``, ``P`` the
    transposed inverse of ``Sigma``'s Cholesky factor), for all components in one batched
    Cholesky, one batched inverse and one batched product (a loop over the components in
    scipy cost more in calls than in arithmetic at a planner's K <= 6 and D of a few): raises
    ``LinAlgError`` if a covariance is not PD.
    """
    d = X.shape[1]
    chol = np.linalg.cholesky(np.asarray(covariances, dtype=np.float64))      # (K, D, D)
    prec = np.swapaxes(np.linalg.inv(chol), 1, 2)                               # (K, D, D)
    z = np.matmul(X[None], prec)                                                # (K, N, D)
    z -= np.matmul(np.asarray(means, dtype=np.float64)[:, None, :], prec)
    log_det = np.log(np.diagonal(prec, axis1=1, axis2=2)).sum(axis=1)           # (K,)
    log_w = np.log(np.maximum(np.asarray(weights, dtype=np.float64), 1e-300))
    out = (log_w + log_det - 0.5 * d * _LOG_2PI)[:, None] - 0.5 * np.einsum("knd,knd->kn", z, z)
    return out.T


try:  # pragma: no cover - exercised where numba is (or is not) installed
    import numba as _numba
except ImportError:  # pragma: no cover
    _numba = None


def _compiled(func):
    """``func`` compiled by numba (cached on disk, reassociation and fused multiply-adds allowed),
    or None without numba."""
    if _numba is None:  # pragma: no cover
        return None
    return _numba.njit(nogil=True, cache=True, fastmath={"reassoc", "contract"})(func)


def _em_kernel(Xt, weights, means, covs, reg_covar, max_iter, tol, resp, Z):
    """:func:`em_from`'s loop compiled: the same E-step (each component's Cholesky factor, the
    whitened residuals by forward substitution, log-sum-exp over the components), M-step (weights,
    means, then covariances about the new means, ``reg_covar`` on the diagonal) and stopping rule,
    in place on ``weights``, ``means``, ``covs``. The sums run in another order than numpy's (and
    BLAS's) and may be reassociated and fused: the result equals :func:`em_from`'s to float
    rounding, not to the bit. ``Xt`` is ``X.T`` (``(D, N)``, C order); ``resp`` ``(K, N)`` and
    ``Z`` ``(D, N)`` are work space. Returns ``(n_iter, status)``: 0, -1 (a covariance not positive
    definite) or -2 (a non-finite log-likelihood)."""
    D, N = Xt.shape
    K = weights.shape[0]
    L = np.zeros((D, D))
    logc = np.empty(K)
    nk = np.empty(K)
    eps = 10.0 * 2.220446049250313e-16
    prev = -np.inf
    it = 0
    for it in range(1, max_iter + 1):
        for k in range(K):
            # Cholesky
            c = covs[k]
            logdet = 0.0
            for i in range(D):
                for j in range(i + 1):
                    s = c[i, j]
                    for m in range(j):
                        s -= L[i, m] * L[j, m]
                    if i == j:
                        if not s > 0.0:
                            return it, -1
                        L[i, i] = math.sqrt(s)
                        logdet += math.log(L[i, i])
                    else:
                        L[i, j] = s / L[j, j]
            logc[k] = math.log(max(weights[k], 1e-300)) - 0.5 * D * _LOG_2PI - logdet
            q = resp[k]
            for n in range(N):
                q[n] = 0.0
            for i in range(D):
                zi = Z[i]
                mu = means[k, i]
                xi = Xt[i]
                for n in range(N):
                    zi[n] = xi[n] - mu
                for j in range(i):
                    lij = L[i, j]
                    zj = Z[j]
                    for n in range(N):
                        zi[n] -= lij * zj[n]
                inv = 1.0 / L[i, i]
                for n in range(N):
                    zi[n] *= inv
                    q[n] += zi[n] * zi[n]
            lc = logc[k]
            for n in range(N):
                q[n] = lc - 0.5 * q[n]
        ll = 0.0
        for n in range(N):
            top = resp[0, n]
            for k in range(1, K):
                if resp[k, n] > top:
                    top = resp[k, n]
            s = 0.0
            for k in range(K):
                e = math.exp(resp[k, n] - top)
                resp[k, n] = e
                s += e
            inv = 1.0 / s
            for k in range(K):
                resp[k, n] *= inv
            ll += top + math.log(s)
        ll /= N
        total = 0.0
        for k in range(K):
            r = resp[k]
            s = 0.0
            for n in range(N):
                s += r[n]
            nk[k] = s + eps
            total += nk[k]
            for i in range(D):
                xi = Xt[i]
                s = 0.0
                for n in range(N):
                    s += r[n] * xi[n]
                means[k, i] = s / nk[k]
            for i in range(D):
                zi = Z[i]
                xi = Xt[i]
                mu = means[k, i]
                for n in range(N):
                    zi[n] = xi[n] - mu
            for i in range(D):
                zi = Z[i]
                for j in range(i + 1):
                    zj = Z[j]
                    s = 0.0
                    for n in range(N):
                        s += r[n] * zi[n] * zj[n]
                    v = s / nk[k]
                    covs[k, i, j] = v
                    covs[k, j, i] = v
                covs[k, i, i] += reg_covar
        for k in range(K):
            weights[k] = nk[k] / total
        if not math.isfinite(ll):
            return it, -2
        if abs(ll - prev) < tol:
            break
        prev = ll
    return it, 0


_em_kernel = _compiled(_em_kernel)


def em_from(
    X: np.ndarray,
    init: Mixture,
    reg_covar: float = 1e-6,
    max_iter: int = 100,
    tol: float = 1e-3,
    compiled: bool = False,
) -> tuple[Mixture, int]:
    """EM for a full-covariance GMM started from ``init`` (same K), no k-means.

    The loop is scikit-learn's (E-step, M-step, stop when the mean log-likelihood of the E-step
    changed by less than ``tol``), without its initialisation: ``GaussianMixture`` with
    ``weights_init``/``means_init``/``precisions_init`` still runs k-means (or an extra M-step)
    on all the data before using them, which for a warm start is most of the cost.

    :param X: ``(N, D)`` samples (standardised, as for :func:`fit_gmm_bic`).
    :param init: the starting mixture over the same D dimensions.
    :param compiled: run the loop compiled (:func:`_em_kernel`, numba): the same updates, 2-4.6x
        faster at 1,000-16,000 samples, equal to float rounding (not to the bit). Without numba
        the numpy loop runs.
    :return: ``(mixture, n_iter)``. Raises ``FloatingPointError`` / ``LinAlgError`` if EM
        produced non-finite or non-PD parameters (the caller falls back to a selection).
    """
    X = np.asarray(X, dtype=np.float64)
    n, d = X.shape
    if init.n_dims != d:
        raise ValueError(f"init has D={init.n_dims}, X has D={d}")
    weights = init.weights.copy()
    means = init.means.copy()
    covs = init.covariances.copy()
    if compiled and _em_kernel is not None:
        Xt = np.ascontiguousarray(X.T)
        n_iter, status = _em_kernel(Xt, weights, means, covs, float(reg_covar), int(max_iter), float(tol),
                                    np.empty((weights.shape[0], n)), np.empty_like(Xt))
        if status == -1:
            raise np.linalg.LinAlgError("EM: a covariance is not positive definite")
        if status == -2:
            raise FloatingPointError("EM log-likelihood is not finite")
        return _checked(weights, means, covs), int(n_iter)
    eye = reg_covar * np.eye(d)
    eps = 10.0 * np.finfo(np.float64).eps
    prev = -np.inf
    n_iter = 0
    for n_iter in range(1, max_iter + 1):
        logp = _component_log_prob(X, weights, means, covs)
        top = logp.max(axis=1, keepdims=True)
        np.subtract(logp, top, out=logp)
        np.exp(logp, out=logp)
        total = logp.sum(axis=1, keepdims=True)
        resp = np.divide(logp, total, out=logp)
        ll = float((top[:, 0] + np.log(total[:, 0])).mean())
        # M-step
        nk = resp.sum(axis=0) + eps
        means = (resp.T @ X) / nk[:, None]
        for j in range(weights.shape[0]):
            diff = X - means[j]
            covs[j] = (resp[:, j, None] * diff).T @ diff / nk[j] + eye
        weights = nk / nk.sum()
        if not np.isfinite(ll):
            raise FloatingPointError("EM log-likelihood is not finite")
        if abs(ll - prev) < tol:
            break
        prev = ll
    return _checked(weights, means, covs), n_iter


def _checked(weights, means, covs) -> Mixture:
    mix = Mixture(weights, means, 0.5 * (covs + covs.transpose(0, 2, 1)))
    if not (np.all(np.isfinite(mix.weights)) and np.all(np.isfinite(mix.means))
            and np.all(np.isfinite(mix.covariances))):
        raise FloatingPointError("EM produced non-finite parameters")
    for j in range(mix.n_components):  # raises LinAlgError if not positive definite
        np.linalg.cholesky(mix.covariances[j])
    return mix


def fit_gmm_bic(
    X: np.ndarray,
    max_components: int = 5,
    held_out_fraction: float = 0.25,
    reg_covar: float = 1e-6,
    seed: int | None = None,
    max_iter: int = 100,
    tol: float = 1e-3,
    refit: bool = True,
    min_split_samples: int = 20,
    criterion: str = "bic",
    compiled: bool = False,
) -> BICSelection:
    """Fit a full-covariance GMM by EM with K chosen by BIC on held-out data.

    1. If ``held_out_fraction > 0`` and there are at least ``min_split_samples`` samples, a seeded
       random permutation splits off ``round(held_out_fraction * N)`` test samples; otherwise the
       BIC is computed on the training data (the textbook BIC).
    2. For ``K = 1 .. min(max_components, distinct training rows, n_train // 2)``: EM with
       k-means initialisation on the training part, ``BIC = -2 sum_test log p(x) +
       n_parameters(K) log(n_test)``. A K whose EM fails is skipped (BIC ``inf``).
    3. The K of minimum BIC wins; with ``refit`` its EM is rerun on all N samples warm-started from
       the training-split solution (so it converges in a few iterations and keeps the same
       components). If everything fails, the closed-form single Gaussian is used.

    :param X: ``(N, D)`` finite samples, N >= 1 (standardise columns beforehand: ``reg_covar`` is
        an absolute variance).
    :param criterion: ``"bic"`` (the paper) or ``"nll"``: ``-2 log-likelihood`` of the held-out
        part without the ``n_parameters log n`` penalty (the held-out split alone guards against
        over-fitting; with no split this would always pick ``max_components``).
    :param compiled: every EM through :func:`em_from`'s compiled loop (the same model and
        selection; the parameters equal to float rounding, not to the bit).
    :return: a :class:`BICSelection`.
    """
    if criterion not in ("bic", "nll"):
        raise ValueError(f"criterion must be 'bic' or 'nll', got {criterion!r}")
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[0] < 1:
        raise ValueError(f"X must have shape (N >= 1, D), got {X.shape}")
    n, d = X.shape
    rng = np.random.default_rng(seed)
    em_seed = None if seed is None else int(rng.integers(2**31 - 1))
    n_test = int(round(held_out_fraction * n))
    held_out = held_out_fraction > 0 and n >= min_split_samples and 1 <= n_test < n
    if held_out:
        perm = rng.permutation(n)
        test, train = X[perm[:n_test]], X[perm[n_test:]]
    else:
        train = test = X
        n_test = n
    k_max = max(1, min(int(max_components), train.shape[0] // 2,
                       _n_distinct_rows(train, int(max_components))))
    bic: dict[int, float] = {}
    fits: dict[int, Mixture] = {}
    stage = KMeansStage(train) if k_max > 1 else None  # the k-means preparation, once for every K
    for k in range(1, k_max + 1):
        try:
            mix = _em(train, k, reg_covar, em_seed, max_iter, tol, stage=stage, compiled=compiled)
            ll = log_likelihood(mix, test).sum()
            score = -2.0 * ll
            if criterion == "bic":
                score += n_parameters(k, d) * math.log(n_test)
            if not np.isfinite(score):
                raise FloatingPointError("non-finite BIC")
        except (ValueError, np.linalg.LinAlgError, FloatingPointError):
            bic[k] = float("inf")
            continue
        bic[k] = float(score)
        fits[k] = mix
    if not fits:
        return BICSelection(single_gaussian(X, reg_covar), 1, bic, train.shape[0], n_test,
                            held_out, True, "EM failed for every K: closed-form Gaussian")
    best = min(fits, key=lambda k: (bic[k], k))
    mixture, did_refit, fallback = fits[best], False, ""
    if refit and held_out:
        try:
            mixture = _em(X, best, reg_covar, em_seed, max_iter, tol, init=fits[best], compiled=compiled)
            did_refit = True
        except (ValueError, np.linalg.LinAlgError, FloatingPointError):
            fallback = "refit on all data failed: kept the training-split fit"
    elif not held_out:
        did_refit = True  # the selection fit already used every sample
    return BICSelection(mixture, best, bic, train.shape[0], n_test, held_out, did_refit, fallback)


# --------------------------------------------------------------------------------------------
# Gaussian Mixture Regression
# --------------------------------------------------------------------------------------------


@dataclass
class GMRTables:
    """Per-component precomputation of GMR for inputs given in an affine encoding.

    The mixture's input vector is ``x = u @ T + t_a`` where ``u`` is what the caller passes
    (e.g. raw state features) and ``t_a`` one of several offsets (e.g. one per action). Then for
    component ``k``:

    * whitened input ``z_k = L_k^-1 (x - mu_k^x) = u @ Wz[k] + bz[a, k]`` (``L_k`` the Cholesky
      factor of ``Sigma_k^xx``; ``|z_k|^2`` is the Mahalanobis distance of Eq. 7),
    * conditional mean ``mu_k(y|x) = u @ wm[k] + bm[a, k]`` (Eq. 5, affine in ``u``),
    * conditional variance ``var[k]`` (Eq. 6, a constant),
    * ``log_norm[k] = log pi_k - 0.5 D_in log 2 pi - log|L_k|``.

    :param Wz: ``(K, P, D_in)``.  :param bz: ``(n_offsets, K, D_in)``.
    :param wm: ``(K, P)``.  :param bm: ``(n_offsets, K)``.
    :param var: ``(K,)``.  :param log_norm: ``(K,)``.
    """

    Wz: np.ndarray
    bz: np.ndarray
    wm: np.ndarray
    bm: np.ndarray
    var: np.ndarray
    log_norm: np.ndarray


def gmr_tables(
    mixture: Mixture,
    T: np.ndarray | None = None,
    offsets: np.ndarray | None = None,
    y_shift: float = 0.0,
    y_scale: float = 1.0,
) -> GMRTables:
    """Precompute GMR of the last dimension on the others, for inputs ``x = u @ T + offsets[a]``.

    The output is reported as ``y_shift + y_scale * y`` (de-standardisation folded in).

    :param mixture: mixture over ``D = D_in + 1`` dimensions, output last.
    :param T: ``(P, D_in)`` input encoding (default identity, ``P = D_in``).
    :param offsets: ``(n_offsets, D_in)`` (default one zero offset).
    """
    k, d = mixture.n_components, mixture.n_dims
    din = d - 1
    T = np.eye(din) if T is None else np.asarray(T, dtype=np.float64)
    offsets = np.zeros((1, din)) if offsets is None else np.asarray(offsets, dtype=np.float64)
    p = T.shape[0]
    Wz = np.empty((k, p, din))
    bz = np.empty((offsets.shape[0], k, din))
    wm = np.empty((k, p))
    bm = np.empty((offsets.shape[0], k))
    var = np.empty(k)
    log_norm = np.empty(k)
    for j in range(k):
        cov = mixture.covariances[j]
        mu_x, mu_y = mixture.means[j, :din], mixture.means[j, din]
        if din:
            chol = np.linalg.cholesky(cov[:din, :din])
            inv_chol = solve_triangular(chol, np.eye(din), lower=True)  # L^-1
            # regression coefficients S_xx^-1 S_xy through the Cholesky factor
            coef = solve_triangular(chol.T, inv_chol @ cov[:din, din], lower=False)
            cond_var = cov[din, din] - cov[din, :din] @ coef
            logdet_half = np.log(np.diag(chol)).sum()
        else:
            inv_chol = np.zeros((0, 0))
            coef = np.zeros(0)
            cond_var = cov[0, 0]
            logdet_half = 0.0
        Wz[j] = T @ inv_chol.T
        bz[:, j, :] = (offsets - mu_x) @ inv_chol.T
        wm[j] = y_scale * (T @ coef)
        bm[:, j] = y_shift + y_scale * (mu_y + (offsets - mu_x) @ coef)
        var[j] = y_scale**2 * max(cond_var, 1e-300)
        log_norm[j] = (
            np.log(max(mixture.weights[j], 1e-300)) - 0.5 * din * _LOG_2PI - logdet_half
        )
    return GMRTables(Wz, bz, wm, bm, var, log_norm)


def gmr_combine(
    z: np.ndarray, m: np.ndarray, log_norm: np.ndarray, var: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Mixture conditional mean and variance from per-component quantities (Eqs. 4 and 7).

    :param z: ``(..., K, D_in)`` whitened inputs (or ``(..., K)`` squared Mahalanobis distances
        if ``z.ndim == m.ndim``).
    :param m: ``(..., K)`` component conditional means ``mu_k(y|x)``.
    :param log_norm: ``(..., K)`` or ``(K,)`` log priors plus log normalisers.
    :param var: ``(..., K)`` or ``(K,)`` component conditional variances.
    :return: mean ``(...)`` and variance ``(...)``. ``beta_k`` is a softmax of
        ``log_norm - |z|^2 / 2`` (log-sum-exp: far-away inputs never give 0/0); the variance
        ``sum_k beta_k (sigma_k^2 + mu_k^2) - mu^2`` is evaluated in the algebraically identical,
        cancellation-free form ``sum_k beta_k (sigma_k^2 + (mu_k - mu)^2)``.
    """
    maha = z if z.ndim == m.ndim else np.einsum("...i,...i->...", z, z)
    logp = log_norm - 0.5 * np.minimum(maha, 1e300)
    logp -= logp.max(axis=-1, keepdims=True)
    beta = np.exp(logp)
    beta /= beta.sum(axis=-1, keepdims=True)
    mean = (beta * m).sum(axis=-1)
    dev = m - mean[..., None]
    variance = (beta * (var + dev * dev)).sum(axis=-1)
    return mean, variance


def gmr_predict(mixture: Mixture, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference GMR: mean and variance of the last dimension given the others.

    :param X: ``(B, D - 1)`` inputs.
    :return: mean ``(B,)`` and variance ``(B,)``.
    """
    X = np.asarray(X, dtype=np.float64)
    tab = gmr_tables(mixture)
    z = np.einsum("bp,kpd->bkd", X, tab.Wz) + tab.bz[0]
    m = X @ tab.wm.T + tab.bm[0]
    return gmr_combine(z, m, tab.log_norm, tab.var)


@dataclass
class ActionFactoredTables:
    """GMR tables for a mixture over ``(s, a, y)`` whose input ``a`` takes few discrete values.

    Ordering the Cholesky factor of ``Sigma_k^{(s,a)}`` with the action first,
    ``z_k = (z0, w - c z0)`` with ``z0 = (a - mu_k^a) / l_k`` (one scalar per action and
    component) and ``w = L_{s|a,k}^-1 (s - mu_k^s)`` (independent of the action), so

        |z_k|^2 / 2 = |w|^2 / 2 - z0 (c . w) + z0^2 (1 + |c|^2) / 2

    and the state-dependent work (``w``, ``c . w`` and the state part of ``mu_k(y|s,a)``) is
    done once per state for all actions.

    :param WT: ``(F, K*F + 2K)`` columns ``[w_1..w_K / sqrt 2 | c_k . w_k | mu_k state part]``.
    :param b: ``(K*F + 2K,)`` the matching constants.
    :param z0: ``(A, K)``.  :param alpha: ``(A, K)``, ``z0^2 (1 + |c|^2) / 2``.
    :param m_action: ``(A, K)`` action part of ``mu_k(y|s,a)``.
    :param var: ``(K,)``.  :param log_norm: ``(K,)``.
    """

    WT: np.ndarray
    b: np.ndarray
    z0: np.ndarray
    alpha: np.ndarray
    m_action: np.ndarray
    var: np.ndarray
    log_norm: np.ndarray


def action_factored_tables(
    mixture: Mixture,
    s_scale: np.ndarray,
    s_shift: np.ndarray,
    action_values: np.ndarray,
    y_scale: float = 1.0,
) -> ActionFactoredTables:
    """Precompute GMR of the last dimension of a mixture over ``(s (F), a (1), y (1))``.

    The mixture sees ``s_std = s * s_scale + s_shift`` and the action as ``action_values[a]``
    (already standardised); outputs are reported times ``y_scale``.
    """
    k_n, d = mixture.n_components, mixture.n_dims
    F = d - 2
    s_scale = np.asarray(s_scale, dtype=np.float64)
    s_shift = np.asarray(s_shift, dtype=np.float64)
    av = np.asarray(action_values, dtype=np.float64)
    half = math.sqrt(0.5)
    WT = np.zeros((F, k_n * F + 2 * k_n))
    b = np.zeros(k_n * F + 2 * k_n)
    z0 = np.empty((av.shape[0], k_n))
    alpha = np.empty((av.shape[0], k_n))
    m_action = np.empty((av.shape[0], k_n))
    var = np.empty(k_n)
    log_norm = np.empty(k_n)
    for k in range(k_n):
        mu, cov = mixture.means[k], mixture.covariances[k]
        Sss, Ssa, Saa = cov[:F, :F], cov[:F, F], cov[F, F]
        l00 = math.sqrt(Saa)
        ls0 = Ssa / l00
        if F:
            Lss = np.linalg.cholesky(Sss - np.outer(ls0, ls0))
            Linv = solve_triangular(Lss, np.eye(F), lower=True)
        else:
            Lss = Linv = np.zeros((0, 0))
        c = Linv @ ls0
        Wk = (Linv * s_scale[None, :]).T                  # w = s @ Wk + bk
        bk = Linv @ (s_shift - mu[:F])
        WT[:, k * F:(k + 1) * F] = half * Wk
        b[k * F:(k + 1) * F] = half * bk
        WT[:, k_n * F + k] = Wk @ c
        b[k_n * F + k] = bk @ c
        # regression of y on (s, a) and the conditional variance
        Sxx, Sxy = cov[:F + 1, :F + 1], cov[:F + 1, F + 1]
        chol = np.linalg.cholesky(Sxx)
        coef = solve_triangular(chol.T, solve_triangular(chol, Sxy, lower=True), lower=False)
        WT[:, k_n * F + k_n + k] = y_scale * coef[:F] * s_scale
        b[k_n * F + k_n + k] = y_scale * (mu[F + 1] + (s_shift - mu[:F]) @ coef[:F]
                                          - mu[F] * coef[F])
        m_action[:, k] = y_scale * coef[F] * av
        z = (av - mu[F]) / l00
        z0[:, k] = z
        alpha[:, k] = 0.5 * z * z * (1.0 + c @ c)
        var[k] = y_scale**2 * max(cov[F + 1, F + 1] - Sxy @ coef, 1e-300)
        log_norm[k] = (np.log(max(mixture.weights[k], 1e-300)) - 0.5 * (F + 1) * _LOG_2PI
                       - math.log(l00) - np.log(np.diag(Lss)).sum())
    return ActionFactoredTables(WT, b, z0, alpha, m_action, var, log_norm)
