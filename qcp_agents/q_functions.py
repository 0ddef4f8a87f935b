"""Q-function approximators for Q-CP: ``Q-hat(s, a)`` with a predictive variance.

Public names:

* :class:`QFunction` -- the base class / protocol every approximator follows.
* :class:`GMRQFunction` -- the paper's approximator (Sec. III-A): a Gaussian mixture over
  (state, action, Q) fitted by EM with K chosen by held-out BIC, queried by Gaussian Mixture
  Regression (Eqs. 2-7).
* :class:`MLPQFunction` -- a small bootstrap ensemble of DQN-style torch Q-networks (the
  paper's future-work direction), with ensemble spread plus residual noise as its variance.

All of them take ``(features (N, F), actions (N,), targets (N,))`` in :meth:`QFunction.fit`,
refit on the whole (aggregated) dataset (from scratch by default; GMRQFunction has opt-in
warm starts and subsampling, docs/performance.md), and answer
:meth:`QFunction.predict` for all actions of a batch of states at once (one UCT node = one row).
Before the first fit they predict the paper's ``Q^0 = 0`` with variance ``prior_variance``.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time

import numpy as np

from qcp_envs.checks import check_positive_float, check_positive_int, check_seed

from . import gmr as _gmr
from .serialization import data_class

# a fitted GMR keeps its mixtures and BIC selections: data a model file may hold
data_class(_gmr.Mixture)
data_class(_gmr.BICSelection)

__all__ = ["QFunction", "GMRQFunction", "MLPQFunction"]


# --------------------------------------------------------------------------------------------
# Base class and validation
# --------------------------------------------------------------------------------------------


#: a BLAS call with m*n*k at most this many multiply-adds stays single-threaded in OpenBLAS
#: (SMP_THRESHOLD_MIN * GEMM_MULTITHREAD_THRESHOLD); keeping big batches in such blocks avoids the
#: 5-30x slow-downs of multithreaded GEMM on small matrices when other processes load the cores.
_BLOCK_MNK = 65536 * 4


def blocked_matmul(u: np.ndarray, W: np.ndarray) -> np.ndarray:
    """``u @ W`` for a 2-D ``W``, computed in row blocks small enough for one BLAS thread."""
    rows = max(64, _BLOCK_MNK // (W.shape[0] * W.shape[1]))
    B = u.shape[0]
    if B <= rows:
        return u @ W
    out = np.empty((B, W.shape[1]), dtype=np.result_type(u, W))
    for i in range(0, B, rows):
        np.matmul(u[i:i + rows], W, out=out[i:i + rows])
    return out


def _standardiser(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column means and scales; a (near-)constant column gets scale 1 so nothing divides by 0."""
    mean = x.mean(axis=0)
    std = x.std(axis=0)
    tiny = 1e-12 * np.maximum(1.0, np.abs(mean))
    std = np.where(std > tiny, std, 1.0)
    return mean, std


class QFunction:
    """Base class of Q-CP's action-value approximators.

    Subclasses implement :meth:`_fit` and :meth:`_predict` (and may override
    :meth:`_predict_actions`); the base class validates every input, answers the prior before
    the first fit and keeps the bookkeeping.

    :param n_features: F, length of a state's feature vector.
    :param n_actions: A, number of discrete actions of the agent.
    :param seed: None or an int; the same data and seed give bit-identical predictions.
    :param prior_variance: predictive variance returned before any fit (mean is ``Q^0 = 0``),
        and for an action that has no sample at all.
    """

    def __init__(self, n_features: int, n_actions: int, seed: int | None = None,
                 prior_variance: float = 1.0) -> None:
        self.n_features = check_positive_int("n_features", n_features)
        self.n_actions = check_positive_int("n_actions", n_actions)
        self.seed = check_seed(seed)
        self.prior_variance = check_positive_float("prior_variance", prior_variance)
        self.n_samples_fitted = 0
        self.fit_seconds_ = 0.0
        self.samples_per_action_ = np.zeros(self.n_actions, dtype=np.int64)

    # -- validation ---------------------------------------------------------------------------

    def _check_features(self, features, name: str = "features") -> np.ndarray:
        try:
            x = np.asarray(features, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be a numeric array of shape (B, {self.n_features}), "
                             f"got {type(features).__name__}") from None
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ValueError(f"{name} must have shape (B, n_features={self.n_features}), "
                             f"got shape {x.shape}")
        if not np.isfinite(x).all():
            bad = np.argwhere(~np.isfinite(x))[0]
            raise ValueError(f"{name} must be finite, got {x[tuple(bad)]} at index "
                             f"{tuple(int(i) for i in bad)}")
        return x

    def _check_actions(self, actions, n_rows: int, name: str = "actions") -> np.ndarray:
        a = np.asarray(actions)
        if a.ndim != 1 or a.shape[0] != n_rows:
            raise ValueError(f"{name} must have shape ({n_rows},) to match the features, "
                             f"got shape {a.shape}")
        if a.dtype.kind in "iu":
            ai = a.astype(np.int64, copy=False)
        elif a.dtype.kind == "f":
            if not np.isfinite(a).all() or np.any(a != np.round(a)):
                raise ValueError(f"{name} must hold integers in [0, {self.n_actions}), got "
                                 f"non-integer values such as {a[a != np.round(a)][:3]}")
            ai = a.astype(np.int64)
        else:
            raise ValueError(f"{name} must be an integer array, got dtype {a.dtype}")
        if ai.size and (ai.min() < 0 or ai.max() >= self.n_actions):
            bad = ai[(ai < 0) | (ai >= self.n_actions)][0]
            raise ValueError(f"{name} must lie in [0, n_actions={self.n_actions}), got {bad}")
        return ai

    def _check_targets(self, targets, n_rows: int) -> np.ndarray:
        try:
            y = np.asarray(targets, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError("targets must be a numeric array of shape (N,)") from None
        if y.ndim != 1 or y.shape[0] != n_rows:
            raise ValueError(f"targets must have shape ({n_rows},) to match the features, "
                             f"got shape {y.shape}")
        if not np.isfinite(y).all():
            i = int(np.flatnonzero(~np.isfinite(y))[0])
            raise ValueError(f"targets must be finite, got {y[i]} at index {i}")
        return y

    # -- public API ---------------------------------------------------------------------------

    @property
    def is_fitted(self) -> bool:
        """True once :meth:`fit` has succeeded."""
        return self.n_samples_fitted > 0

    def fit(self, features, actions, targets) -> "QFunction":
        """Fit on the whole dataset: from scratch, unless the subclass was built with an
        incremental option (GMRQFunction's ``warm_start`` / ``reselect_every`` /
        ``reselect_growth``, MLPQFunction's ``warm_start``), which reuse the previous fit.

        :param features: ``(N, F)`` finite floats, N >= 1.
        :param actions: ``(N,)`` integers in ``[0, n_actions)``.
        :param targets: ``(N,)`` finite floats (the Q-learning targets of Eq. 1).
        :return: self.
        """
        type(self).fit_many([(self, features, actions, targets)])
        return self

    @classmethod
    def fit_many(cls, jobs: list) -> None:
        """Fit several approximators of this class, each on its own ``(q, features, actions,
        targets)``: what :meth:`fit` does for each, in one go where the subclass can batch the
        work (MLPQFunction trains all their ensembles in one loop)."""
        checked = []
        for q, features, actions, targets in jobs:
            x = q._check_features(features)
            if x.shape[0] == 0:
                raise ValueError("features must contain at least one sample, got shape "
                                 f"{x.shape}")
            checked.append((q, x, q._check_actions(actions, x.shape[0]), q._check_targets(targets, x.shape[0])))
        start = time.perf_counter()
        cls._fit_many(checked)
        seconds = (time.perf_counter() - start) / max(len(checked), 1)
        for q, x, a, _ in checked:
            q.fit_seconds_ = seconds
            q.n_samples_fitted = int(x.shape[0])
            q.samples_per_action_ = np.bincount(a, minlength=q.n_actions).astype(np.int64)

    @classmethod
    def _fit_many(cls, checked: list) -> None:
        for q, x, a, y in checked:
            q._fit(x, a, y)

    def predict(self, features) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of Q for every action.

        :param features: ``(B, F)``.
        :return: ``mean (B, A)``, ``variance (B, A)`` (variance > 0).
        """
        x = self._check_features(features)
        if not self.n_samples_fitted:
            shape = (x.shape[0], self.n_actions)
            return np.zeros(shape), np.full(shape, self.prior_variance)
        return self._predict(x)

    def predict_actions(self, features, actions) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of Q for one given action per row.

        :param features: ``(B, F)``.  :param actions: ``(B,)`` integers in ``[0, A)``.
        :return: ``mean (B,)``, ``variance (B,)``.
        """
        x = self._check_features(features)
        a = self._check_actions(actions, x.shape[0])
        if not self.n_samples_fitted:
            return np.zeros(x.shape[0]), np.full(x.shape[0], self.prior_variance)
        return self._predict_actions(x, a)

    def __call__(self, features) -> tuple[np.ndarray, np.ndarray]:
        return self.predict(features)

    def state_dict(self) -> dict:
        """Everything the approximator holds, settings and fitted state (numpy arrays and plain
        values, a deep copy), tagged with its class: what :meth:`load_state_dict` takes back."""
        return {"q_function_class": type(self).__name__, **copy.deepcopy(vars(self))}

    def load_state_dict(self, state: dict) -> None:
        """Become the approximator :meth:`state_dict` described (same class and sizes)."""
        if not isinstance(state, dict) or "q_function_class" not in state:
            raise ValueError(f"a {type(self).__name__} state must be a dict from state_dict(), got {type(state).__name__}")
        got = (state["q_function_class"], state.get("n_features"), state.get("n_actions"))
        want = (type(self).__name__, self.n_features, self.n_actions)
        if got != want:
            raise ValueError(f"cannot load a {got[0]}(n_features={got[1]}, n_actions={got[2]}) state into a "
                             f"{want[0]}(n_features={want[1]}, n_actions={want[2]})")
        fresh = copy.deepcopy({k: v for k, v in state.items() if k != "q_function_class"})
        self.__dict__.clear()
        self.__dict__.update(fresh)

    # -- to implement -------------------------------------------------------------------------

    def _fit(self, x: np.ndarray, a: np.ndarray, y: np.ndarray) -> None:
        raise NotImplementedError

    def _predict(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _predict_actions(self, x: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mean, var = self._predict(x)
        rows = np.arange(x.shape[0])
        return mean[rows, a], var[rows, a]

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(n_features={self.n_features}, n_actions={self.n_actions}, "
                f"fitted={self.is_fitted}, n_samples={self.n_samples_fitted})")


# --------------------------------------------------------------------------------------------
# Gaussian Mixture Regression
# --------------------------------------------------------------------------------------------


class GMRQFunction(QFunction):
    """The paper's Q-function: Gaussian Mixture Regression over the aggregated dataset.

    Fitting standardises every column (features, the action index in joint mode, Q) with the
    dataset's mean and standard deviation (constant columns get scale 1), fits a full-covariance
    GMM by EM with k-means initialisation choosing ``K in 1..max_components`` by BIC on a
    held-out split (:func:`qcp_agents.gmr.fit_gmm_bic`), and refits the chosen K on all samples
    (warm start). It then folds the standardisation and the per-component regression into a
    few matrices, so that :meth:`predict` is one matrix product plus a log-sum-exp. In joint
    mode the state-dependent part is computed once per state for all actions
    (:func:`qcp_agents.gmr.action_factored_tables`).

    :param n_features: F.
    :param n_actions: A.
    :param max_components: largest K tried by the BIC selection (paper: 5 or 6).
    :param mode: ``"per_action"`` (default; one mixture over (s, Q) per action: measured better
        on categorical actions, see docs/q_functions.md) or ``"joint"`` (the paper's single
        mixture over (s, a, Q) with the action index as one scalar input dimension).
    :param held_out_fraction: share of the samples on which the BIC is computed (0 = on the
        training data itself). Datasets under ``min_split_samples`` are never split.
    :param reg_covar: variance added to every covariance diagonal, in standardised units.
    :param seed: None or int (split, k-means and EM are seeded from it).
    :param prior_variance: variance before any fit and for an action with no sample.
    :param max_iter: EM iterations per K.
    :param tol: EM convergence tolerance on the mean log-likelihood.
    :param refit: refit the chosen K on all data (True) or keep the training-split fit.
    :param min_split_samples: below this many samples (per mixture) the BIC is computed on the
        training data instead of a held-out split.
    :param criterion: ``"bic"`` (the paper: held-out BIC) or ``"nll"`` (held-out negative
        log-likelihood, no parameter penalty).
    :param fit_threads: BLAS/OpenMP threads during :meth:`fit` (``threadpoolctl``, restored
        afterwards); None leaves them alone. 1 is the default because EM/k-means on a loaded
        machine ran 20-40x slower with 2 threads than with 1 (see docs/q_functions.md).

    Incremental refits (all off by default: every :meth:`fit` is the paper's from-scratch BIC
    selection; measured trade-offs in docs/performance.md). A mixture's K is *re-selected* (the
    full held-out BIC selection over ``1..max_components``, from scratch) on the first fit, when
    the previous fit of that mixture cannot be reused (an action not seen before, too few
    samples or distinct rows for its K, a failed EM), on every ``reselect_every``-th fit, and
    when its sample count has grown by the factor ``reselect_growth`` since its last selection.
    Every other fit keeps the previous K and runs one EM on all the mixture's samples:

    :param warm_start: start that EM from the previous fit's mixture, mapped affinely into the
        new standardisation (the column means and scales move as the dataset grows), instead
        of from k-means (:func:`qcp_agents.gmr.em_from`).
    :param reselect_every: re-select K on fits number ``0, N, 2N, ...`` of this object (1: every
        fit, the paper; 0: never by count). ``None`` (default): 1, or 0 when ``warm_start``.
    :param reselect_growth: re-select K for a mixture once it has ``reselect_growth`` times the
        samples it had at its last selection (so O(log N) selections over a run). ``None``
        (default): 2.0 when ``warm_start`` and ``reselect_every`` is None, otherwise off;
        0 turns it off explicitly.
    :param max_fit_samples: if a mixture has more samples than this, the selection and EM see a
        seeded uniform subsample of this size (the standardisation still uses all samples). The
        paper is silent on this; None (default) fits on everything. Makes the refit cost bounded
        in the dataset size.
    """

    MODES = ("per_action", "joint")
    # class-level defaults, so that objects pickled before these options existed still load
    warm_start = False
    reselect_every = None
    reselect_growth = None
    max_fit_samples = None
    _n_fits = 0
    _selected_at: list = []

    def __init__(self, n_features: int, n_actions: int, max_components: int = 5,
                 mode: str = "per_action", held_out_fraction: float = 0.25,
                 reg_covar: float = 1e-4, seed: int | None = None, prior_variance: float = 1.0,
                 max_iter: int = 100, tol: float = 1e-3, refit: bool = True,
                 min_split_samples: int = 20, criterion: str = "bic",
                 fit_threads: int | None = 1, warm_start: bool = False,
                 reselect_every: int | None = None, reselect_growth: float | None = None,
                 max_fit_samples: int | None = None) -> None:
        super().__init__(n_features, n_actions, seed, prior_variance)
        self.warm_start = bool(warm_start)
        self.reselect_every = None if reselect_every is None else check_positive_int("reselect_every", reselect_every, minimum=0)
        if reselect_growth is not None:
            g = check_positive_float("reselect_growth", reselect_growth, allow_zero=True)
            if 0 < g <= 1:
                raise ValueError(f"reselect_growth must be None, 0 (off) or > 1, "
                                 f"got {reselect_growth!r}")
            reselect_growth = g
        self.reselect_growth = reselect_growth
        self.max_fit_samples = None if max_fit_samples is None else check_positive_int("max_fit_samples", max_fit_samples, minimum=2)
        if criterion not in ("bic", "nll"):
            raise ValueError(f"criterion must be 'bic' or 'nll', got {criterion!r}")
        self.criterion = criterion
        self.fit_threads = None if fit_threads is None else check_positive_int("fit_threads", fit_threads)
        self.max_components = check_positive_int("max_components", max_components)
        if mode not in self.MODES:
            raise ValueError(f"mode must be one of {self.MODES}, got {mode!r}")
        self.mode = mode
        hf = check_positive_float("held_out_fraction", held_out_fraction, allow_zero=True)
        if hf >= 1.0:
            raise ValueError(f"held_out_fraction must be in [0, 1), got {held_out_fraction!r}")
        self.held_out_fraction = hf
        self.reg_covar = check_positive_float("reg_covar", reg_covar)
        self.max_iter = check_positive_int("max_iter", max_iter)
        self.tol = check_positive_float("tol", tol)
        self.refit = bool(refit)
        self.min_split_samples = check_positive_int("min_split_samples", min_split_samples)
        # fitted state (plain numpy: pickles small and fast)
        self.n_components_: int | np.ndarray | None = None
        self.bic_: dict | list | None = None
        self.selection_: list = []
        self._std_mixtures: list = []   # standardised mixtures (None for an unseen action)
        self._scaling: dict = {}
        self._tables: dict = {}
        self._n_fits = 0                # fits done by this object (the reselect_every clock)
        self._selected_at = []          # per mixture: its sample count at its last selection

    # -- fitting ------------------------------------------------------------------------------

    def _seed_for(self, i: int):
        if self.seed is None:
            return None
        return int(np.random.SeedSequence([self.seed, i]).generate_state(1)[0] >> 1)

    def _select(self, data: np.ndarray, i: int) -> _gmr.BICSelection:
        return _gmr.fit_gmm_bic(
            data, max_components=self.max_components, held_out_fraction=self.held_out_fraction,
            reg_covar=self.reg_covar, seed=self._seed_for(i), max_iter=self.max_iter,
            tol=self.tol, refit=self.refit, min_split_samples=self.min_split_samples,
            criterion=self.criterion)

    def _fit(self, x, a, y):
        if self.fit_threads is None:
            return self._fit_unlimited(x, a, y)
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=self.fit_threads):
            return self._fit_unlimited(x, a, y)

    # -- incremental refits --------------------------------------------------------------------

    def _effective_schedule(self) -> tuple[int, float]:
        every = self.reselect_every
        if every is None:
            every = 0 if self.warm_start else 1
        growth = self.reselect_growth
        if growth is None:
            growth = 2.0 if (self.warm_start and self.reselect_every is None) else 0.0
        return int(every), float(growth)

    def _previous(self, old_scaling: dict, slot: int, with_action: bool):
        """Slot's previous standardised mixture mapped into the new standardisation, or None.

        Old standardised ``u`` is raw ``u * old_std + old_mean``; the new standardised value is
        ``(raw - new_mean) / new_std``: per dimension ``u * old_std / new_std +
        (old_mean - new_mean) / new_std``, an affine map (:meth:`Mixture.affine`).
        """
        if not old_scaling or slot >= len(self._std_mixtures):
            return None
        mix = self._std_mixtures[slot]
        if mix is None or (with_action and "a_mean" not in old_scaling):
            return None
        new = self._scaling
        keys = [("s_mean", "s_std")] + ([("a_mean", "a_std")] if with_action else []) \
            + [("q_mean", "q_std")]
        old_m = np.concatenate([np.atleast_1d(old_scaling[m]) for m, _ in keys])
        old_s = np.concatenate([np.atleast_1d(old_scaling[sd]) for _, sd in keys])
        new_m = np.concatenate([np.atleast_1d(new[m]) for m, _ in keys])
        new_s = np.concatenate([np.atleast_1d(new[sd]) for _, sd in keys])
        if old_m.shape[0] != mix.n_dims:
            return None
        return mix.affine(old_s / new_s, (old_m - new_m) / new_s)

    def _subsample(self, data: np.ndarray, i: int) -> np.ndarray:
        cap = self.max_fit_samples
        if cap is None or data.shape[0] <= cap:
            return data
        seed = None if self.seed is None else [self.seed, i, data.shape[0], 1]
        rows = np.random.default_rng(seed).choice(data.shape[0], size=cap, replace=False)
        rows.sort()  # keep the data's order (and memory access pattern)
        return data[rows]

    def _fit_mixture(self, data: np.ndarray, i: int, slot: int, prev, prev_sel,
                     reselect: bool) -> _gmr.BICSelection:
        """One mixture (``slot``; ``i`` its seed index): BIC selection or a kept-K refit."""
        n_rows = data.shape[0]
        fit_data = self._subsample(data, i)
        every, growth = self._effective_schedule()
        last = self._selected_at[slot] if slot < len(self._selected_at) else 0
        if not reselect and (prev is None or prev_sel is None or last <= 0
                             or (growth > 0 and n_rows >= growth * last)):
            reselect = True
        if not reselect:
            k = prev.n_components
            if (fit_data.shape[0] < 2 * k
                    or _gmr._n_distinct_rows(fit_data, k) < k):
                reselect = True
        if not reselect:
            try:
                if self.warm_start:
                    mix, n_iter = _gmr.em_from(fit_data, prev, self.reg_covar, self.max_iter,
                                               self.tol)
                    how = "warm"
                else:
                    mix = _gmr._em(fit_data, k, self.reg_covar, self._seed_for(i),
                                   self.max_iter, self.tol)
                    n_iter, how = 0, "kept_k"
                sel = _gmr.BICSelection(mix, k, dict(prev_sel.bic), fit_data.shape[0], 0,
                                        False, True, "", how, n_iter)
                self._selected_at[slot] = last
                return sel
            except (ValueError, np.linalg.LinAlgError, FloatingPointError):
                pass  # fall back to a selection from scratch
        sel = self._select(fit_data, i)
        self._selected_at[slot] = n_rows
        return sel

    def _fit_unlimited(self, x, a, y):
        F, A = self.n_features, self.n_actions
        every, _ = self._effective_schedule()
        old_scaling = self._scaling if self.n_samples_fitted else {}
        old_selection = list(self.selection_) if self.n_samples_fitted else []
        n_slots = 1 if self.mode == "joint" else A
        self._selected_at = (list(self._selected_at) + [0] * n_slots)[:n_slots]
        reselect = every == 1 or (every > 0 and self._n_fits % every == 0) or not old_scaling
        s_mean, s_std = _standardiser(x)
        q_mean, q_std = _standardiser(y[:, None])
        q_mean, q_std = float(q_mean[0]), float(q_std[0])
        xs = (x - s_mean) / s_std
        ys = ((y - q_mean) / q_std)[:, None]
        self._scaling = dict(s_mean=s_mean, s_std=s_std, q_mean=q_mean, q_std=q_std)
        self.selection_ = []

        def prev_sel(slot):
            return old_selection[slot] if slot < len(old_selection) else None

        self._n_fits += 1
        if self.mode == "joint":
            a_mean, a_std = _standardiser(a[:, None].astype(np.float64))
            a_mean, a_std = float(a_mean[0]), float(a_std[0])
            self._scaling.update(a_mean=a_mean, a_std=a_std)
            data = np.hstack([xs, ((a - a_mean) / a_std)[:, None], ys])
            prev = None if reselect else self._previous(old_scaling, 0, True)
            sel = self._fit_mixture(data, 0, 0, prev, prev_sel(0), reselect)
            self.selection_ = [sel]
            self._std_mixtures = [sel.mixture]
            self.n_components_ = sel.n_components
            self.bic_ = sel.bic
            ft = _gmr.action_factored_tables(
                sel.mixture, 1.0 / s_std, -s_mean / s_std, (np.arange(A) - a_mean) / a_std,
                q_std)
            K = sel.mixture.n_components
            lead = ft.log_norm - ft.alpha                                  # (A, K)
            self._tables = dict(
                K=K, KF=K * F,
                # [s, 1] @ WTw -> half-whitened w_k; [s, 1] @ WTc -> (c_k . w_k, mu_k state part)
                WTw=np.ascontiguousarray(np.vstack([ft.WT, ft.b])[:, :K * F]),
                WTc=np.ascontiguousarray(np.vstack([ft.WT, ft.b])[:, K * F:]),
                lead=lead, z0=ft.z0, m_action=ft.m_action,
                # one gather per call in predict_actions: [lead | z0 | m_action]
                per_action=np.ascontiguousarray(np.hstack([lead, ft.z0, ft.m_action])),
                var=ft.var, ones=np.ones(K), q_mean=q_mean)
            return
        else:
            T = np.diag(1.0 / s_std)
            offset = (-s_mean / s_std)[None, :]
            prevs = [None if reselect else self._previous(old_scaling, act, False)
                     for act in range(A)]
            self._std_mixtures, tabs, ks, bics = [], [], [], []
            for act in range(A):
                rows = a == act
                if not rows.any():
                    self._std_mixtures.append(None)
                    self.selection_.append(None)
                    self._selected_at[act] = 0
                    tabs.append(None)
                    ks.append(0)
                    bics.append({})
                    continue
                sel = self._fit_mixture(np.hstack([xs[rows], ys[rows]]), act + 1, act,
                                        prevs[act], prev_sel(act), reselect)
                self.selection_.append(sel)
                self._std_mixtures.append(sel.mixture)
                tabs.append(_gmr.gmr_tables(sel.mixture, T, offset, 0.0, q_std))
                ks.append(sel.n_components)
                bics.append(sel.bic)
            self.n_components_ = np.asarray(ks)
            self.bic_ = bics
        self._pack(tabs)

    def _pack(self, tabs: list) -> None:
        """Per-action mode: lay the per-component tables out for one matrix product per call.

        For action ``g``'s mixture (K components over the F state features) the columns of its
        ``(F + 1, C)`` matrix are ``[z_1 .. z_K (K*F, scaled by 1/sqrt 2) | mu_1 .. mu_K (K)]``
        and its rows ``[s | constant]``, so that ``[s, 1] @ W`` gives every half-whitened input
        and every (Q-centred) component conditional mean at once. Mixtures with fewer
        components are padded with weight ``exp(-1e300)``; an action with no sample is one
        component that answers the prior ``(0, prior_variance)``.
        """
        F = self.n_features
        din = F
        K = max(t.log_norm.shape[0] for t in tabs if t is not None)
        KD = K * din
        C = KD + K
        G = len(tabs)
        W = np.zeros((G, C, din + 1))
        log_norm = np.full((G, K, 1), _gmr.PAD_LOG_WEIGHT)
        var = np.ones((G, K, 1))
        half = math.sqrt(0.5)
        for g, t in enumerate(tabs):
            if t is None:  # action never seen: the prior, mean exactly 0 once Q_mean is added
                log_norm[g, 0, 0] = 0.0
                var[g, 0, 0] = self.prior_variance
                W[g, KD, din] = -self._scaling["q_mean"]
                continue
            k = t.log_norm.shape[0]
            W[g, : k * din, :din] = half * t.Wz.transpose(0, 2, 1).reshape(k * din, din)
            W[g, : k * din, din] = half * t.bz[0].reshape(k * din)
            W[g, KD: KD + k, :din] = t.wm
            W[g, KD: KD + k, din] = t.bm[0]
            log_norm[g, :k, 0] = t.log_norm
            var[g, :k, 0] = t.var
        # component means are stored centred (Q - Q_mean): the mean is added back at the end
        tab = dict(K=K, din=din, KD=KD, C=C, ones=np.ones(K), q_mean=self._scaling["q_mean"])
        # stored transposed, (inputs, C): a batch is computed as u @ W -> (B, C), row-major,
        # so that a big batch can be split into row blocks written in place (see _matmul)
        # transposed, (F + 1, C) per action, last row the constant: [s, 1] @ W
        WT = W.transpose(0, 2, 1)                                               # (A, F+1, C)
        tab.update(
            WT=np.ascontiguousarray(WT),
            WT_all=np.ascontiguousarray(WT.transpose(1, 0, 2).reshape(F + 1, G * C)),
            log_norm=log_norm[:, :, 0], var=var[:, :, 0])
        self._tables = tab

    # -- prediction ---------------------------------------------------------------------------

    @staticmethod
    def _matmul(u: np.ndarray, WT: np.ndarray) -> np.ndarray:
        return blocked_matmul(u, WT)

    @classmethod
    def _combine(cls, P, t, log_norm, var):
        """Per-action mode: mean/variance from ``P (..., C)`` (Eqs. 4-7).

        ``P[..., :K*D_in]`` are the half-whitened inputs ``z_k / sqrt 2`` and ``P[..., K*D_in:]``
        the centred component means ``mu_k(Q|x) - Q_mean``.
        """
        K, din, KD = t["K"], t["din"], t["KD"]
        lead = P.shape[:-1]
        Z = P[..., :KD].reshape(lead + (K, din))
        logp = np.einsum("...kd,...kd->...k", Z, Z)                  # |z_k|^2 / 2
        np.subtract(log_norm, logp, out=logp)                         # log pi_k N_k(x)
        return cls._finish(logp, P[..., KD:], var, t)

    @staticmethod
    def _finish(logp, M, var, t):
        """``beta_k`` by log-sum-exp from ``log pi_k N_k`` (modified in place), then Eq. 4.

        Returns None if the result is not finite (only for absurdly far inputs, whose squared
        distance overflows); the caller then retries with clipped values.
        """
        K = logp.shape[-1]
        lead = logp.shape[:-1]
        flat = logp.reshape(-1, K)
        if flat.shape[0] > 64:  # numpy reductions over a short last axis are slow: loop K
            top = flat[:, 0].copy()
            for k in range(1, K):
                np.maximum(top, flat[:, k], out=top)
            flat -= top[:, None]
        else:
            flat -= flat.max(axis=-1, keepdims=True)
        beta = np.exp(logp, out=logp)                                 # unnormalised beta_k
        inv_total = 1.0 / (flat @ t["ones"]).reshape(lead)
        mean = np.einsum("...k,...k->...", beta, M)                   # M: mu_k - Q_mean
        mean *= inv_total
        # law of total variance: E_beta[sigma_k^2] + Var_beta[mu_k], the second as
        # E[mu_k^2] - mu^2 on Q-centred means (clamped at 0 against rounding)
        spread = np.einsum("...k,...k,...k->...", beta, M, M)
        spread *= inv_total
        spread -= mean * mean
        np.maximum(spread, 0.0, out=spread)
        variance = np.einsum("...k,...k->...", beta, var)
        variance *= inv_total
        variance += spread
        mean += t["q_mean"]
        if not np.isfinite(variance).all():
            return None
        return mean, variance

    def _joint_state_part(self, x, clip):
        """Joint mode, per state: ``|w_k|^2 / 2``, ``c_k . w_k`` and the state part of mu_k."""
        t = self._tables
        u = self._with_ones(x)
        W = self._matmul(u, t["WTw"])
        CM = self._matmul(u, t["WTc"])
        if clip:
            np.clip(W, -1e150, 1e150, out=W)
            np.clip(CM, -1e150, 1e150, out=CM)
        K = t["K"]
        W = W.reshape(x.shape[0], K, -1)
        hw = np.einsum("bkf,bkf->bk", W, W)
        return hw, CM[:, :K], CM[:, K:]

    @staticmethod
    def _with_ones(x):
        u = np.empty((x.shape[0], x.shape[1] + 1))
        u[:, :-1] = x
        u[:, -1] = 1.0
        return u

    @staticmethod
    def _safe(fn):
        out = fn(False)
        if out is None:
            with np.errstate(all="ignore"):
                out = fn(True)
        return out

    def _predict(self, x):
        t = self._tables
        if self.mode == "joint":
            def run(clip):
                hw, cw, ms = self._joint_state_part(x, clip)
                logp = t["lead"] - hw[:, None, :]                             # (B, A, K)
                logp += cw[:, None, :] * t["z0"]
                M = ms[:, None, :] + t["m_action"]
                return self._finish(logp, M, t["var"], t)
            return self._safe(run)

        def run(clip):
            P = self._matmul(self._with_ones(x), t["WT_all"])
            P = P.reshape(x.shape[0], self.n_actions, t["C"])                 # (B, A, C)
            if clip:
                np.clip(P, -1e150, 1e150, out=P)
            return self._combine(P, t, t["log_norm"], t["var"])

        return self._safe(run)

    def _predict_actions(self, x, a):
        t = self._tables
        if self.mode == "joint":
            def run(clip):
                hw, cw, ms = self._joint_state_part(x, clip)
                g = t["per_action"][a]                                        # (B, 3K)
                K = t["K"]
                logp = g[:, :K] - hw                                          # (B, K)
                cw *= g[:, K:2 * K]
                logp += cw
                M = g[:, 2 * K:]
                M += ms
                return self._finish(logp, M, t["var"], t)
            return self._safe(run)
        mean = np.empty(x.shape[0])
        var = np.empty(x.shape[0])
        u = self._with_ones(x)
        for act in np.unique(a):
            rows = np.flatnonzero(a == act)

            def run(clip, rows=rows, act=act):
                P = self._matmul(u[rows], t["WT"][act])
                if clip:
                    np.clip(P, -1e150, 1e150, out=P)
                return self._combine(P, t, t["log_norm"][act], t["var"][act])

            mean[rows], var[rows] = self._safe(run)
        return mean, var

    # -- diagnostics --------------------------------------------------------------------------

    def _raw_mixture(self, mix: _gmr.Mixture, with_action: bool) -> _gmr.Mixture:
        s = self._scaling
        scale = [s["s_std"]]
        shift = [s["s_mean"]]
        if with_action:
            scale.append([s["a_std"]])
            shift.append([s["a_mean"]])
        scale.append([s["q_std"]])
        shift.append([s["q_mean"]])
        return mix.affine(np.concatenate(scale), np.concatenate(shift))

    @property
    def mixture_(self) -> _gmr.Mixture:
        """Joint mode: the fitted mixture over raw ``(s, a, Q)`` (``D = F + 2``)."""
        if self.mode != "joint" or not self.is_fitted:
            raise AttributeError("mixture_ exists only for a fitted joint-mode GMRQFunction; "
                                 "use mixtures_ in per_action mode")
        return self._raw_mixture(self._std_mixtures[0], True)

    @property
    def mixtures_(self) -> list:
        """Per-action mode: one raw-unit mixture over ``(s, Q)`` per action (None if unseen)."""
        if not self.is_fitted:
            raise AttributeError("mixtures_ exists only after fit")
        if self.mode == "joint":
            return [self.mixture_]
        return [None if m is None else self._raw_mixture(m, False) for m in self._std_mixtures]


# --------------------------------------------------------------------------------------------
# Torch ensemble
# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _torch_threads(n: int):
    import torch

    old = torch.get_num_threads()
    if old != n:
        torch.set_num_threads(n)
    try:
        yield torch
    finally:
        if old != n:
            torch.set_num_threads(old)


class MLPQFunction(QFunction):
    """Bootstrap ensemble of small DQN-style Q-networks (one output per action).

    Each of ``n_ensemble`` members is an MLP ``F -> hidden -> A`` (ReLU) trained with Adam on its
    own bootstrap resample of the dataset, the squared error counted only on the taken action's
    output. The ensemble is trained as one batched network (``torch.bmm``), single-threaded
    inside :meth:`fit` (restored afterwards), with every random draw from a seeded
    ``torch.Generator`` (the global RNG is never touched). Inputs and targets are standardised.

    Prediction runs in numpy on the stored weights:

    * mean = average of the members' outputs;
    * variance (``variance="epistemic"``, default) = the variance across members: how uncertain
      ``Q-hat(s, a)`` is as an estimate of ``Q(s, a)``, which shrinks with data; with
      ``variance="predictive"`` plus ``noise_var[a]``, the mean squared out-of-bag residual of the
      samples of action ``a`` (the spread of single returns around Q, which does not shrink; in-sample
      residual where no sample is out of bag). Floored at ``min_variance``.

    An action without any sample answers the prior ``(0, prior_variance)``.

    :param hidden: hidden layer widths.
    :param n_ensemble: members (1 = no bootstrap, variance = residual noise only).
    :param epochs: passes over the data (in mini-batches), capped by ``max_steps``.
    :param batch_size: mini-batch size per member.
    :param lr: Adam learning rate.
    :param weight_decay: Adam L2 penalty.
    :param max_steps: upper bound on gradient steps (keeps big datasets cheap).
    :param min_steps: lower bound on gradient steps (keeps tiny datasets learnable).
    :param min_variance: floor of the predictive variance, in squared target units.
    :param warm_start: refit from the previous fit's weights (re-expressed exactly in the new
        data's standardisation) for ``warm_steps`` gradient steps, instead of from a fresh
        initialisation for ``min_steps``-``max_steps``: the dataset grows by a few percent per
        Q-CP iteration, so the previous networks are close (docs/performance.md measures both).
    :param warm_steps: gradient steps of a warm-started refit.
    :param variance: ``"epistemic"`` or ``"predictive"`` (see above). Q-CP's delta margin draws from
        it (docs/algorithm.md measures both).
    """

    warm_start = False  # class defaults: objects pickled before these options existed still load
    warm_steps = 50
    variance = "predictive"
    _n_fits = 0

    def __init__(self, n_features: int, n_actions: int, hidden: tuple = (32, 32),
                 n_ensemble: int = 5, epochs: int = 30, batch_size: int = 128,
                 lr: float = 5e-3, weight_decay: float = 0.0, max_steps: int = 600,
                 min_steps: int = 200, seed: int | None = None, prior_variance: float = 1.0,
                 min_variance: float = 1e-6, warm_start: bool = True, warm_steps: int = 30,
                 variance: str = "epistemic") -> None:
        super().__init__(n_features, n_actions, seed, prior_variance)
        if variance not in ("epistemic", "predictive"):
            raise ValueError(f"variance must be 'epistemic' or 'predictive', got {variance!r}")
        self.variance = variance
        self.hidden = tuple(check_positive_int("hidden[i]", h) for h in hidden)
        self.n_ensemble = check_positive_int("n_ensemble", n_ensemble)
        self.epochs = check_positive_int("epochs", epochs)
        self.batch_size = check_positive_int("batch_size", batch_size)
        self.lr = check_positive_float("lr", lr)
        self.weight_decay = check_positive_float("weight_decay", weight_decay, allow_zero=True)
        self.max_steps = check_positive_int("max_steps", max_steps)
        self.min_steps = check_positive_int("min_steps", min_steps, minimum=0)
        self.min_variance = check_positive_float("min_variance", min_variance)
        self.warm_start = bool(warm_start)
        self.warm_steps = check_positive_int("warm_steps", warm_steps)
        self._n_fits = 0               # fits done (each draws its own bootstrap and mini-batches)
        self._weights: list = []       # [(W (E, in, out), b (E, 1, out)) ...] float32 numpy
        self._scaling: dict = {}
        self.noise_var_ = np.full(self.n_actions, self.prior_variance)
        self.n_steps_ = 0
        self.final_loss_ = float("nan")

    def _rescaled_weights(self, new: dict) -> list:
        """The previous fit's weights computing the same function of raw inputs and targets in the
        new standardisation ``new``: the first layer absorbs the inputs' new mean and scale, the
        last layer the targets'."""
        old = self._scaling
        layers = [(W.astype(np.float64), b.astype(np.float64)) for W, b in self._weights]
        W, b = layers[0]
        ratio = (new["s_std"] / old["s_std"])[None, :, None]           # x_old = x_new * ratio + shift
        shift = ((new["s_mean"] - old["s_mean"]) / old["s_std"])[None, None, :]
        layers[0] = (W * ratio, b + shift @ W)
        W, b = layers[-1]
        scale = old["q_std"] / new["q_std"]
        layers[-1] = (W * scale, b * scale + (old["q_mean"] - new["q_mean"]) / new["q_std"])
        return [(W.astype(np.float32), b.astype(np.float32)) for W, b in layers]

    def _fit(self, x, a, y):
        type(self)._fit_many([(self, x, a, y)])

    def _batch_key(self) -> tuple:
        """Approximators with equal keys can be trained in one loop (:meth:`_fit_many`)."""
        return (self.n_features, self.n_actions, self.hidden, self.lr, self.weight_decay, self.batch_size)

    @classmethod
    def _fit_many(cls, checked: list) -> None:
        """Train the ensembles of several approximators as one batched network (their members
        side by side), each member on a bootstrap of its own approximator's data."""
        groups: dict[tuple, list] = {}
        for job in checked:
            groups.setdefault(job[0]._batch_key(), []).append(job)
        for jobs in groups.values():
            prepared = [q._prepare(x, a, y) for q, x, a, y in jobs]
            _train_ensembles(prepared)
            for (q, _, a, _), job in zip(jobs, prepared):
                q._finish(job, a)

    def _prepare(self, x, a, y) -> dict:
        """Standardise this fit's data and set up its members' start (warm or fresh) and seed."""
        s_mean, s_std = _standardiser(x)
        q_mean, q_std = _standardiser(y[:, None])
        q_mean, q_std = float(q_mean[0]), float(q_std[0])
        scaling = dict(s_mean=s_mean, s_std=s_std, q_mean=q_mean, q_std=q_std)
        warm = self.warm_start and bool(self._weights) and self._weights[0][0].shape[0] == self.n_ensemble
        previous = self._rescaled_weights(scaling) if warm else None
        self._scaling = scaling
        seed = self.seed if self.seed is not None else int(np.random.SeedSequence().entropy % 2**63)
        if self.warm_start:  # successive fits draw fresh bootstraps and mini-batches
            seed = int(np.random.SeedSequence([seed, self._n_fits]).generate_state(1)[0])
        self._n_fits += 1
        N = x.shape[0]
        bs = min(self.batch_size, N)
        steps = self.epochs * math.ceil(N / bs)
        steps = self.warm_steps if previous is not None else max(self.min_steps, min(self.max_steps, steps))
        return dict(q=self, xs=((x - s_mean) / s_std).astype(np.float32), a=a,
                    ys=((y - q_mean) / q_std).astype(np.float32), previous=previous, seed=seed, steps=steps)

    def _finish(self, job: dict, a: np.ndarray) -> None:
        """Keep the trained weights; the residual noise per action from out-of-bag predictions (only
        ``variance="predictive"`` uses it: the epistemic default skips that pass over the data)."""
        self._weights, self.n_steps_, self.final_loss_ = job["weights"], job["steps"], job["loss"]
        if self.variance != "predictive":
            return
        xs, ys, counts = job["xs"], job["ys"], job["counts"]
        N, E = xs.shape[0], self.n_ensemble
        out = self._members(xs)[:, np.arange(N), a]                    # (E, N) standardised
        oob = counts == 0 if E > 1 else np.zeros((E, N), dtype=bool)
        n_oob = oob.sum(axis=0)
        pred_oob = np.where(n_oob > 0, (out * oob).sum(axis=0) / np.maximum(n_oob, 1),
                            out.mean(axis=0))
        resid2 = ((pred_oob - ys) * self._scaling["q_std"]) ** 2
        overall = float(resid2.mean())
        noise = np.full(self.n_actions, self.prior_variance)
        for act in range(self.n_actions):
            r = resid2[a == act]
            if r.size:
                # shrink towards the overall residual when an action has few samples
                noise[act] = (r.sum() + overall) / (r.size + 1)
        self.noise_var_ = np.maximum(noise, self.min_variance)

    def _members(self, xs: np.ndarray) -> np.ndarray:
        """Standardised outputs of every member, ``(E, B, A)``, float32.

        One 2-D (BLAS) product per member and layer: numpy's broadcast ``matmul`` over a
        stack is an order of magnitude slower here.
        """
        last = len(self._weights) - 1
        out = np.empty((self.n_ensemble, xs.shape[0], self.n_actions), dtype=np.float32)
        for e in range(self.n_ensemble):
            h = xs
            for i, (W, b) in enumerate(self._weights):
                h = blocked_matmul(h, W[e])
                h += b[e]
                if i < last:
                    np.maximum(h, 0.0, out=h)
            out[e] = h
        return out

    def predict_members(self, features) -> np.ndarray:
        """Every ensemble member's ``Q-hat(s, a)``, ``(E, B, A)`` in target units (before the first
        fit: ``(1, B, A)`` zeros), from which a policy can measure how certain a ranking is."""
        return type(self).predict_members_many([self], [features])[0]

    @classmethod
    def predict_members_many(cls, qs: list, features: list) -> list[np.ndarray]:
        """:meth:`predict_members` of several fitted approximators (one input batch each): their
        members' forward passes as one batched product per layer where they have the same shapes."""
        xs = [q._check_features(f) for q, f in zip(qs, features)]
        if not all(q.n_samples_fitted for q in qs):
            return [q.predict_members(x) if q.n_samples_fitted else np.zeros((1, x.shape[0], q.n_actions))
                    for q, x in zip(qs, xs)]
        scaled = [((x - q._scaling["s_mean"]) / q._scaling["s_std"]).astype(np.float32) for q, x in zip(qs, xs)]
        same = len({(q._batch_key(), q.n_ensemble, x.shape[0]) for q, x in zip(qs, xs)}) == 1
        if same and xs[0].shape[0] <= cls._STACKED_ROWS:
            outs = cls._stacked_members(qs, scaled)
        else:
            outs = [q._members(x) for q, x in zip(qs, scaled)]
        return [q._scaling["q_mean"] + q._scaling["q_std"] * out.astype(np.float64) for q, out in zip(qs, outs)]

    #: up to this many input rows, the members of several approximators run as one stacked product
    #: (numpy's batched matmul is 4-6x faster than a loop for small batches, slower for large ones)
    _STACKED_ROWS = 256

    @staticmethod
    def _stacked_members(qs: list, scaled: list) -> list[np.ndarray]:
        n, E = len(qs), qs[0].n_ensemble
        h = np.repeat(np.stack(scaled), E, axis=0)                     # (n E, B, D)
        last = len(qs[0]._weights) - 1
        for i in range(last + 1):
            W = np.concatenate([q._weights[i][0] for q in qs])           # (n E, in, out)
            b = np.concatenate([q._weights[i][1] for q in qs])
            h = np.matmul(h, W)
            h += b
            if i < last:
                np.maximum(h, 0.0, out=h)
        return list(h.reshape(n, E, h.shape[1], h.shape[2]))

    def _predict(self, x):
        s = self._scaling
        xs = ((x - s["s_mean"]) / s["s_std"]).astype(np.float32)
        out = self._members(xs).astype(np.float64)                  # (E, B, A)
        mean = s["q_mean"] + s["q_std"] * out.mean(axis=0)
        if out.shape[0] > 1:
            spread = (s["q_std"] ** 2) * out.var(axis=0)
        else:
            spread = np.zeros(mean.shape)
        var = np.maximum(spread + self.noise_var_ if self.variance == "predictive" else spread, self.min_variance)
        unseen = self.samples_per_action_ == 0
        if unseen.any():
            mean[:, unseen] = 0.0
            var[:, unseen] = self.prior_variance
        return mean, var


def _train_ensembles(jobs: list) -> None:
    """Adam on the members of every job at once (one ``torch.bmm`` per layer for all of them): job
    ``j``'s ``E`` members each see their own bootstrap of job ``j``'s rows and mini-batches of
    ``batch_size`` of them, for the largest of the jobs' step counts. Every random draw comes from a
    generator seeded by the jobs' seeds. Fills ``weights``, ``counts`` and ``loss`` of every job."""
    first = jobs[0]["q"]
    E = first.n_ensemble
    with _torch_threads(1) as torch:
        g = torch.Generator().manual_seed(int(np.random.SeedSequence([job["seed"] for job in jobs]).generate_state(1)[0]))
        sizes = (first.n_features, *first.hidden, first.n_actions)
        params = []
        for i, (fan_in, fan_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            Ws, bs_ = [], []
            for job in jobs:
                if job["previous"] is not None:
                    W, b = (torch.from_numpy(v.copy()) for v in job["previous"][i])
                else:
                    bound = 1.0 / math.sqrt(fan_in)
                    W = (torch.rand(E, fan_in, fan_out, generator=g) * 2 - 1) * bound
                    b = (torch.rand(E, 1, fan_out, generator=g) * 2 - 1) * bound
                Ws.append(W)
                bs_.append(b)
            params += [torch.cat(Ws).requires_grad_(), torch.cat(bs_).requires_grad_()]
        X = torch.from_numpy(np.concatenate([job["xs"] for job in jobs]))
        Y = torch.from_numpy(np.concatenate([job["ys"] for job in jobs]))
        Aidx = torch.from_numpy(np.concatenate([job["a"] for job in jobs]))
        sizes_n = [job["xs"].shape[0] for job in jobs]
        offsets = np.concatenate([[0], np.cumsum(sizes_n)[:-1]])
        boots = []
        for job, n, off in zip(jobs, sizes_n, offsets):
            boot = torch.randint(0, n, (E, n), generator=g) if E > 1 else torch.arange(n)[None, :]
            job["counts"] = np.stack([np.bincount(row.numpy(), minlength=n) for row in boot])
            boots.append(boot + int(off))
        bs = min(first.batch_size, min(sizes_n))
        opt = torch.optim.Adam(params, lr=first.lr, weight_decay=first.weight_decay, fused=True)
        member = torch.arange(E)[:, None]
        steps = max(job["steps"] for job in jobs)
        loss = torch.zeros(len(jobs))
        for _ in range(steps):
            rows = torch.cat([boot[member, torch.randint(0, n, (E, bs), generator=g)]
                              for boot, n in zip(boots, sizes_n)])            # (len(jobs) E, bs)
            h = X[rows]
            for li in range(0, len(params), 2):
                h = torch.baddbmm(params[li + 1], h, params[li])
                if li + 2 < len(params):
                    h = torch.relu(h)
            pred = h.gather(2, Aidx[rows].unsqueeze(-1)).squeeze(-1)
            per_member = ((pred - Y[rows]) ** 2).mean(dim=1)
            opt.zero_grad(set_to_none=True)
            per_member.sum().backward()
            opt.step()
            loss = per_member.detach()
        for j, job in enumerate(jobs):
            part = slice(j * E, (j + 1) * E)
            job["weights"] = [(params[i].detach()[part].numpy().copy(), params[i + 1].detach()[part].numpy().copy())
                              for i in range(0, len(params), 2)]
            job["loss"] = float(loss[part].mean())
            job["steps"] = steps
