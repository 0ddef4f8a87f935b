"""What every Q-function approximator shares: the :class:`QFunction` base class (input checks, the
prior before the first fit, ``fit`` / ``fit_many`` / ``predict`` / ``state_dict``) and two small
numerics, :func:`blocked_matmul` (big batches in single-threaded BLAS blocks) and
:func:`standardiser` (column means and scales)."""

from __future__ import annotations

import copy
import time
from typing import NamedTuple

import numpy as np

from qcp_envs.checks import check_positive_float, check_positive_int, check_seed

#: the layout of :meth:`QFunction.state_dict`, saved in it as ``"state_version"``. Version 1 is a
#: state without the tag: what qcp-bench wrote before it (model files of format 2 up to issue 25),
#: each class's ``_from_version_1`` says what it meant.
STATE_VERSION = 2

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


def standardiser(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column means and scales; a (near-)constant column gets scale 1 so nothing divides by 0."""
    return scale_guard(x.mean(axis=0), x.std(axis=0))


def scale_guard(mean: np.ndarray, std: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`standardiser` from the columns' mean and standard deviation."""
    tiny = 1e-12 * np.maximum(1.0, np.abs(mean))
    std = np.where(std > tiny, std, 1.0)
    return mean, std


class CodedRows(NamedTuple):
    """Input rows given as codes into a table of distinct rows: row ``i`` is ``table[codes[i]]``.
    What a planner keeps of its dataset's inputs (:class:`~qcp_agents.dataset.InputCodes`), which
    :meth:`QFunction.fit_many` takes in place of a features array: an approximator that reads the
    table (:attr:`QFunction.takes_coded_rows`) works on its distinct rows, any other gets the
    rows gathered (the same array as the features it stands for)."""

    table: np.ndarray  #: (T, F) float64
    codes: np.ndarray  #: (N,) int64 in [0, T)

    def rows(self) -> np.ndarray:
        """The ``(N, F)`` rows themselves."""
        return self.table[self.codes]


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

    #: :meth:`_fit_many` takes a job's features as :class:`CodedRows` (checked: finite table,
    #: codes in range) and computes the same fit as on the rows they stand for
    takes_coded_rows = False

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
            x = q._check_coded(features) if isinstance(features, CodedRows) else q._check_features(features)
            n = len(x.codes) if isinstance(x, CodedRows) else x.shape[0]
            if n == 0:
                raise ValueError("features must contain at least one sample, got shape "
                                 f"{(0, q.n_features)}")
            checked.append((q, x, q._check_actions(actions, n), q._check_targets(targets, n)))
        start = time.perf_counter()
        cls._fit_many(checked)
        seconds = (time.perf_counter() - start) / max(len(checked), 1)
        for q, x, a, _ in checked:
            q.fit_seconds_ = seconds
            q.n_samples_fitted = int(len(a))
            q.samples_per_action_ = np.bincount(a, minlength=q.n_actions).astype(np.int64)

    def _check_coded(self, features: CodedRows):
        """Coded rows as :meth:`fit_many` hands them on: kept where this class takes them and the
        table is finite with codes in range, else the rows gathered and checked as features."""
        table, codes = features
        if (self.takes_coded_rows and isinstance(table, np.ndarray) and table.dtype == np.float64 and table.ndim == 2
                and table.shape[1] == self.n_features and table.flags.c_contiguous and isinstance(codes, np.ndarray)
                and codes.ndim == 1 and codes.dtype == np.int64 and np.isfinite(table).all()
                and (codes.size == 0 or (codes.min() >= 0 and codes.max() < len(table)))):
            return features
        return self._check_features(CodedRows(np.asarray(table), np.asarray(codes)).rows())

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

    def predict_mean(self, features) -> np.ndarray:
        """:meth:`predict`'s mean alone, ``(B, A)`` (a subclass may skip the variance's work)."""
        return self.predict(features)[0]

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
        values, a deep copy), tagged with its class and :data:`STATE_VERSION`: what
        :meth:`load_state_dict` takes back."""
        return {"q_function_class": type(self).__name__, "state_version": STATE_VERSION,
                **copy.deepcopy(vars(self))}

    def load_state_dict(self, state: dict) -> None:
        """Become the approximator :meth:`state_dict` described (same class and sizes). A version-1
        state loads as it was saved or is refused (``_from_version_1``); any other version than
        these two, or a state without every attribute this class holds, is a ValueError."""
        name = type(self).__name__
        if not isinstance(state, dict) or "q_function_class" not in state:
            raise ValueError(f"a {name} state must be a dict from state_dict(), got {type(state).__name__}")
        got = (state["q_function_class"], state.get("n_features"), state.get("n_actions"))
        want = (name, self.n_features, self.n_actions)
        if got != want:
            raise ValueError(f"cannot load a {got[0]}(n_features={got[1]}, n_actions={got[2]}) state into a "
                             f"{want[0]}(n_features={want[1]}, n_actions={want[2]})")
        version = state.get("state_version", 1)
        fields = {k: v for k, v in state.items() if k not in ("q_function_class", "state_version")}
        if version == 1:
            fields = self._from_version_1(fields)
        elif version != STATE_VERSION:
            raise ValueError(f"cannot load a {name} state of version {version!r}: this qcp-bench reads version "
                             f"{STATE_VERSION} (and 1, the untagged states written before it)")
        missing, unexpected = sorted(vars(self).keys() - fields.keys()), sorted(fields.keys() - vars(self).keys())
        if missing or unexpected:
            raise ValueError(f"cannot load this {name} state of version {version!r} as version {STATE_VERSION}: "
                             f"it lacks {missing} and has {unexpected} besides")
        fresh = copy.deepcopy(fields)
        self.__dict__.clear()
        self.__dict__.update(fresh)

    def _from_version_1(self, fields: dict) -> dict:
        """A version-1 state's attributes as this version's: version 1 differed only in
        GMRQFunction's settings (its override)."""
        return fields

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
