"""The paper's Q-function (Sec. III-A): :class:`GMRQFunction`, a Gaussian mixture over (state,
action, Q) fitted by EM with K chosen by held-out BIC and queried by Gaussian Mixture Regression
(Eqs. 2-7), with its opt-in incremental refits (the K re-selection schedule, warm starts,
subsampling) and the tables its prediction is packed into. The mixture math itself is
:mod:`qcp_agents.gmr`."""

from __future__ import annotations

import math

import numpy as np

from qcp_envs.checks import check_positive_float, check_positive_int

from .. import gmr as _gmr
from ..serialization import data_class
from .base import STATE_VERSION, QFunction, blocked_matmul, standardiser
from .kernels import gmr_rows

# a fitted GMR keeps its mixtures and BIC selections: data a model file may hold
data_class(_gmr.Mixture)
data_class(_gmr.BICSelection)

#: BLAS/OpenMP threads during a fit: EM + k-means with 2 threads on a loaded machine took 1.3-2.4 s
#: instead of 0.06 s for 1,000 samples (docs/q_functions.md)
FIT_THREADS = 1
#: below this many samples a mixture's BIC is computed on its training data (a held-out quarter
#: would be under 5 rows)
MIN_SPLIT_SAMPLES = 20


_CONTROLLER = None


def _fit_thread_limits():
    """``threadpoolctl.threadpool_limits(limits=FIT_THREADS)`` through one controller kept for the
    process: ``threadpool_limits`` looks the loaded libraries up again on every call (5 ms, a
    few % of a small refit). The controller is made once numpy's, scipy's and scikit-learn's
    pools (all a fit uses: scikit-learn's k-means is imported first) are loaded."""
    global _CONTROLLER
    if _CONTROLLER is None:
        import scipy.linalg  # noqa: F401
        import sklearn.cluster  # noqa: F401
        from threadpoolctl import ThreadpoolController

        _CONTROLLER = ThreadpoolController()
    return _CONTROLLER.limit(limits=FIT_THREADS)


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
        training data itself). A mixture with fewer than :data:`MIN_SPLIT_SAMPLES` (20) samples
        is never split.
    :param reg_covar: variance added to every covariance diagonal, in standardised units.
    :param seed: None or int (split, k-means and EM are seeded from it).
    :param prior_variance: variance before any fit and for an action with no sample.
    :param max_iter: EM iterations per K.
    :param tol: EM convergence tolerance on the mean log-likelihood.
    :param refit: refit the chosen K on all data (True) or keep the training-split fit.
    :param criterion: ``"bic"`` (the paper: held-out BIC) or ``"nll"`` (held-out negative
        log-likelihood, no parameter penalty).
    :param em: ``"numpy"`` (default) or ``"compiled"``: every EM of a fit through the compiled
        loop of :func:`qcp_agents.gmr.em_from` (numba; the same model, k-means starts and
        selection, parameters equal to float rounding but not to the bit, so a run's later
        values part from the numpy loop's at the first rounding that flips a decision; measured
        in docs/performance.md, "GMR's refit"). Without numba the numpy loop runs.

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
    EM = ("numpy", "compiled")

    def __init__(self, n_features: int, n_actions: int, max_components: int = 5,
                 mode: str = "per_action", held_out_fraction: float = 0.25,
                 reg_covar: float = 1e-4, seed: int | None = None, prior_variance: float = 1.0,
                 max_iter: int = 100, tol: float = 1e-3, refit: bool = True,
                 criterion: str = "bic", warm_start: bool = False,
                 reselect_every: int | None = None, reselect_growth: float | None = None,
                 max_fit_samples: int | None = None, em: str = "numpy") -> None:
        super().__init__(n_features, n_actions, seed, prior_variance)
        if em not in self.EM:
            raise ValueError(f"em must be one of {self.EM}, got {em!r}")
        self.em = em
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
        # fitted state (plain numpy: a model file holds it as arrays)
        self.n_components_: int | np.ndarray | None = None
        self.bic_: dict | list | None = None
        self.selection_: list = []
        self._std_mixtures: list = []   # standardised mixtures (None for an unseen action)
        self._scaling: dict = {}
        self._tables: dict = {}
        self._n_fits = 0                # fits done by this object (the reselect_every clock)
        self._selected_at = []          # per mixture: its sample count at its last selection

    def _from_version_1(self, fields: dict) -> dict:
        """Version 1 also held the settings ``fit_threads`` and ``min_split_samples``, now the fixed
        :data:`FIT_THREADS` and :data:`MIN_SPLIT_SAMPLES`: a state saved with those values loads as
        saved; one saved with another value would fit differently here, so it is refused."""
        fields = dict(fields)
        for setting, fixed in (("fit_threads", FIT_THREADS), ("min_split_samples", MIN_SPLIT_SAMPLES)):
            saved = fields.pop(setting, None)
            if saved != fixed:
                raise ValueError(f"cannot load a GMRQFunction state of version 1 saved with {setting}={saved!r}: "
                                 f"version {STATE_VERSION} has no {setting} and always uses {fixed}")
        return fields

    # -- fitting ------------------------------------------------------------------------------

    def _seed_for(self, i: int):
        if self.seed is None:
            return None
        return int(np.random.SeedSequence([self.seed, i]).generate_state(1)[0] >> 1)

    def _select(self, data: np.ndarray, i: int) -> _gmr.BICSelection:
        return _gmr.fit_gmm_bic(
            data, max_components=self.max_components, held_out_fraction=self.held_out_fraction,
            reg_covar=self.reg_covar, seed=self._seed_for(i), max_iter=self.max_iter,
            tol=self.tol, refit=self.refit, min_split_samples=MIN_SPLIT_SAMPLES,
            criterion=self.criterion, compiled=self.em == "compiled")

    def load_state_dict(self, state: dict) -> None:
        """As :meth:`QFunction.load_state_dict`; a state saved before the ``em`` setting existed
        loads with the loop it was fitted with, ``"numpy"``."""
        if isinstance(state, dict) and "q_function_class" in state and "em" not in state:
            state = {**state, "em": "numpy"}
        if isinstance(state, dict) and state.get("em", "numpy") not in self.EM:
            raise ValueError(f"a GMRQFunction state's em must be one of {self.EM}, got {state['em']!r}")
        super().load_state_dict(state)

    def _fit(self, x, a, y):
        with _fit_thread_limits():  # restored afterwards
            self._fit_mixtures(x, a, y)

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
                                               self.tol, compiled=self.em == "compiled")
                    how = "warm"
                else:
                    mix = _gmr._em(fit_data, k, self.reg_covar, self._seed_for(i),
                                   self.max_iter, self.tol, compiled=self.em == "compiled")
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

    def _fit_mixtures(self, x, a, y):
        F, A = self.n_features, self.n_actions
        every, _ = self._effective_schedule()
        old_scaling = self._scaling if self.n_samples_fitted else {}
        old_selection = list(self.selection_) if self.n_samples_fitted else []
        n_slots = 1 if self.mode == "joint" else A
        self._selected_at = (list(self._selected_at) + [0] * n_slots)[:n_slots]
        reselect = every == 1 or (every > 0 and self._n_fits % every == 0) or not old_scaling
        s_mean, s_std = standardiser(x)
        q_mean, q_std = standardiser(y[:, None])
        q_mean, q_std = float(q_mean[0]), float(q_std[0])
        xs = (x - s_mean) / s_std
        ys = ((y - q_mean) / q_std)[:, None]
        self._scaling = dict(s_mean=s_mean, s_std=s_std, q_mean=q_mean, q_std=q_std)
        self.selection_ = []

        def prev_sel(slot):
            return old_selection[slot] if slot < len(old_selection) else None

        self._n_fits += 1
        if self.mode == "joint":
            a_mean, a_std = standardiser(a[:, None].astype(np.float64))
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

    def predict_rows(self, features) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`predict`, each row computed on its own in a fixed order by the compiled kernel
        :func:`~qcp_agents.q_functions.kernels.gmr_rows` (per-action mode; joint mode: :meth:`predict`),
        so that a row's value does not depend on its batch: what the team policy predicts and what
        the compiled search computes, to the bit. It agrees with :meth:`predict` to rounding."""
        tables = self.row_tables()
        if tables is None:
            return self.predict(features)
        x = np.ascontiguousarray(self._check_features(features), dtype=np.float64)
        mean = np.empty((x.shape[0], self.n_actions))
        var = np.empty((x.shape[0], self.n_actions))
        WT, log_norm, v, K, KD, q_mean = tables
        gmr_rows(WT, log_norm, v, K, KD, q_mean, x, mean, var)
        return mean, var

    def row_tables(self) -> tuple | None:
        """The fitted per-action tables as :func:`~qcp_agents.q_functions.kernels.gmr_rows` reads
        them, ``(WT (A, F + 1, C), log_norm (A, K), var (A, K), K, K * F, q_mean)``, or None
        (joint mode, before a fit, or without numba)."""
        if self.mode != "per_action" or not self.n_samples_fitted or not getattr(gmr_rows, "compiled", False):
            return None
        t = self._tables
        return (t["WT"], np.ascontiguousarray(t["log_norm"]), np.ascontiguousarray(t["var"]), int(t["K"]),
                int(t["KD"]), float(t["q_mean"]))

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
