"""Alg. 1's data: each agent's aggregated dataset ``D_j^{0:i}``, its samples' ``Q-hat`` inputs as
codes into the distinct rows they use, and the Eq. 1 targets recomputed from them at every refit."""

from __future__ import annotations

from typing import Any

import numpy as np

from qcp_agents.policies import QPolicy
from qcp_agents.q_functions.base import CodedRows
from qcp_agents.q_functions.kernels import coded_values, encode_rows


class AggregatedDataset:
    """``D_j^{0:i}``: one agent's samples of all iterations: ``(s, a_j, Q^i_j(s, a_j))`` with the
    reward ``r`` and successor ``s'`` they came from (so targets can be recomputed).

    Each column is an array of the dataset's length; :meth:`extend` appends to buffers with room
    to spare (the columns are their first rows), so a team step's samples cost their own copy
    rather than one of the whole dataset. The buffers are no attribute of the dataset's
    (``vars`` holds the columns alone, what a model file saves)."""

    __slots__ = ("__dict__", "__weakref__", "_buffers")

    def __init__(self, n_features: int) -> None:
        self._buffers: dict[str, np.ndarray] = {}
        self.features = np.empty((0, n_features))
        self.actions = np.empty(0, dtype=np.int64)
        self.targets = np.empty(0)
        self.rewards = np.empty(0)
        self.next_features = np.empty((0, n_features))
        self.next_terminal = np.empty(0, dtype=bool)
        self.search_values = np.empty(0)
        self.steps = np.empty(0, dtype=np.int64)  # the steps a sample's reward spans (1: a search's edge)
        self.last_rewards = np.empty(0)  # the reward of its last step (a terminal end's value)
        self.iterations = np.empty(0, dtype=np.int64)

    def extend(self, iteration: int, **columns: np.ndarray) -> None:
        n = len(columns["actions"])
        columns["iterations"] = np.full(n, iteration, dtype=np.int64)
        columns.setdefault("steps", np.ones(n, dtype=np.int64))  # one-step samples, a search's edges
        columns.setdefault("last_rewards", columns["rewards"])
        for name, value in columns.items():
            setattr(self, name, self._appended(name, getattr(self, name), np.asarray(value)))

    def _appended(self, name: str, column: np.ndarray, value: np.ndarray) -> np.ndarray:
        """``np.concatenate([column, value])``'s values, as the first rows of a buffer kept for
        ``name`` (one twice the size when the room runs out, or where ``column`` is not the
        buffer's: set from outside, or of another dtype than the concatenation's)."""
        if getattr(self, "_buffers", None) is None:  # a dataset made without __init__ (copied, unpickled)
            self._buffers = {}
        n, k = len(column), len(value)
        dtype = np.result_type(column, value)
        buffer = self._buffers.get(name)
        ours = (buffer is not None and column.base is buffer and column.ctypes.data == buffer.ctypes.data
                and buffer.dtype == dtype and value.shape[1:] == column.shape[1:] and len(buffer) >= n + k)
        if not ours:
            if value.shape[1:] != column.shape[1:] or value.ndim != column.ndim:
                return np.concatenate([column, value])  # numpy's error, or its broadcast
            buffer = np.empty((max(2 * (n + k), 64), *column.shape[1:]), dtype=dtype)
            buffer[:n] = column
            self._buffers[name] = buffer
        buffer[n:n + k] = value
        return buffer[:n + k]

    @classmethod
    def from_columns(cls, columns: Any, n_features: int) -> "AggregatedDataset":
        """A dataset from its saved columns (``vars`` of one), checked: the columns a dataset has,
        arrays of one length, the feature columns ``(N, n_features)``; a ValueError otherwise."""
        dataset = cls(n_features)
        fields = vars(dataset)
        if not isinstance(columns, dict) or any(k not in fields for k in columns):
            extra = sorted(map(str, columns)) if isinstance(columns, dict) else type(columns).__name__
            raise ValueError(f"a saved dataset holds the columns {', '.join(fields)}, got {extra}")
        for key, value in columns.items():
            empty = fields[key]
            if (not isinstance(value, np.ndarray) or value.ndim != empty.ndim or value.shape[1:] != empty.shape[1:]
                    or value.dtype.kind != empty.dtype.kind):
                raise ValueError(f"a saved dataset's column {key} must be a {empty.dtype} array of shape "
                                 f"(N, *{empty.shape[1:]}), got {getattr(value, 'dtype', type(value).__name__)} "
                                 f"{getattr(value, 'shape', '')}")
            setattr(dataset, key, value)
        n = len(dataset)
        lengths = {k: len(v) for k, v in vars(dataset).items() if k not in ("steps", "last_rewards") or len(v)}
        if any(length != n for length in lengths.values()):
            raise ValueError(f"a saved dataset's columns have different lengths {lengths}")
        dataset.fill_one_step_columns()
        return dataset

    def __len__(self) -> int:
        return len(self.actions)

    def fill_one_step_columns(self) -> None:
        """A dataset saved before samples could span several steps: every sample spans one."""
        if len(self.steps) != len(self):
            self.steps = np.ones(len(self), dtype=np.int64)
            self.last_rewards = self.rewards.copy()


class InputCodes:
    """One agent's samples as indices into the distinct ``Q-hat`` input rows they use
    (:meth:`QPolicy.value_inputs`): each sample's ``(s, a)`` rows and its ``(s', a')`` rows for
    every ``a'``. The dataset only grows and the inputs of a sample never change, so new samples
    are encoded once, as they arrive, and an Eq. 1 relabel of the whole dataset predicts the
    distinct rows alone (a lattice game's thousands of them instead of a sort of ``6 x`` the
    dataset's rows at every refit)."""

    def __init__(self) -> None:
        self.table = np.empty((0, 0))  # the distinct input rows, in order of first use
        self.index: dict[bytes, int] = {}  # row bytes -> code, without numba
        self._rows: np.ndarray | None = None  # with numba: the table's buffer (table = its first rows)
        self._slots = np.empty(0, dtype=np.int64)  # and its open-addressing slots (encode_rows)
        self.pair = np.empty((0, 1), dtype=np.int64)  # (N, 1): the row of (s, a)
        self.after = np.empty((0, 1), dtype=np.int64)  # (N, A) or (N, 1): the rows of s' (every a')

    def __len__(self) -> int:
        return len(self.pair)

    def _codes(self, x: np.ndarray, n: int) -> np.ndarray:
        """``(n, rows per sample)`` codes of ``x``'s rows; rows not seen before join the table."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        if encode_rows.compiled:
            return self._encode(x).reshape(n, -1)
        codes, new = np.empty(len(x), dtype=np.int64), []
        for i, row in enumerate(x):
            key = row.tobytes()
            code = self.index.get(key)
            if code is None:
                code = self.index[key] = len(self.index)
                new.append(row)
            codes[i] = code
        if new:
            self.table = np.concatenate([self.table.reshape(-1, x.shape[1]), np.stack(new)])
        return codes.reshape(n, -1)

    def _encode(self, x: np.ndarray) -> np.ndarray:
        """The compiled ``_codes``: the same codes and table (numbered in order of first use)."""
        T, (R, width) = len(self.table), x.shape
        if self._rows is None or len(self._rows) < T + R:  # room for every row being new
            rows = np.empty((max(2 * (T + R), 64), width))
            rows[:T] = self.table.reshape(T, width)
            self._rows = rows
        if len(self._slots) < 2 * (T + R):  # a larger table of slots: the distinct rows again, in order
            size = 16
            while size < 4 * (T + R):
                size *= 2
            self._slots = np.full(size, -1, dtype=np.int64)
            words = self._rows.view(np.uint32)
            encode_rows(words, 0, self._slots, words[:T].copy(), np.empty(T, dtype=np.int64))
        codes = np.empty(R, dtype=np.int64)
        T = encode_rows(self._rows.view(np.uint32), T, self._slots, x.view(np.uint32), codes)
        self.table = self._rows[:T]
        return codes

    def extend(self, policy: QPolicy, agent: int, data: AggregatedDataset) -> None:
        """Encode the samples of ``data`` not encoded yet, sample by sample (its ``(s, a)`` row,
        then its ``s'`` rows): the table is the same however the samples arrived in batches, so a
        reloaded dataset, encoded at once, predicts bit for bit as the run that collected it."""
        new_samples = slice(len(self), len(data))
        n = len(data.actions[new_samples])
        if n == 0:
            return
        pair = policy.value_inputs(agent, data.features[new_samples], data.actions[new_samples])
        after = policy.value_inputs(agent, data.next_features[new_samples])
        width = pair.shape[1]
        rows = np.concatenate([pair.reshape(n, -1, width), after.reshape(n, -1, width)], axis=1)
        codes = self._codes(rows.reshape(-1, width), n)
        self.pair = np.concatenate([self.pair, codes[:, :1]])
        self.after = np.concatenate([self.after.reshape(-1, codes.shape[1] - 1), codes[:, 1:]])

    def inputs(self) -> CodedRows:
        """Every encoded sample's ``(s, a)`` input row, as codes into :attr:`table`: the rows
        ``QPolicy.inputs_of`` computes for the samples (what ``Q-hat`` is fitted on)."""
        return CodedRows(self.table, self.pair[:, 0])

    def values(self, policy: QPolicy, agent: int, data: AggregatedDataset, rows: slice):
        """``(Q-hat(s, a), max_a' Q-hat(s', a'))`` of the samples ``rows``, from one prediction of
        the distinct input rows (the gathers and maxima in one compiled pass,
        :func:`~qcp_agents.q_functions.kernels.coded_values`, where its maxima are numpy's bits)."""
        q = policy.q_functions[agent].predict_mean(self.table)  # (distinct, 1) or (distinct, A)
        if coded_values.compiled and type(policy).values_from is QPolicy.values_from and len(self.table):
            pair, after = np.ascontiguousarray(self.pair[rows, 0]), np.ascontiguousarray(self.after[rows])
            q_sa, q_next = np.empty(len(pair)), np.empty(len(pair))
            if coded_values(np.ascontiguousarray(q, dtype=np.float64), pair, after,
                            np.ascontiguousarray(data.actions[rows], dtype=np.int64), policy.inputs == "state",
                            q_sa, q_next):
                return q_sa, q_next
        q_sa = policy.values_from(q[self.pair[rows, 0]], data.actions[rows])
        q_next = policy.values_from(q[self.after[rows].ravel()]).reshape(len(q_sa), -1).max(axis=1)
        return q_sa, q_next


def q_learning_targets(data: AggregatedDataset, rows: slice, q_sa: np.ndarray, q_next: np.ndarray, alpha: float,
                       gamma: float, target: str = "q_learning") -> np.ndarray:
    """Eq. 1: ``Q-hat(s,a) + alpha (G - Q-hat(s,a))`` for ``rows`` of ``data``, with ``G = r + gamma
    max_a' Q-hat(s',a')`` (a terminal ``s'`` is absorbing, worth ``r / (1 - gamma)``) or, with
    ``target="search_value"``, the search's backed-up value of ``(s, a)``. A sample spanning ``n``
    executed steps has ``r`` their discounted rewards and ``gamma^n`` before the bootstrap."""
    if target == "search_value":
        ret = data.search_values[rows]
    else:
        reward, terminal = data.rewards[rows], data.next_terminal[rows]
        discount = np.power(gamma, data.steps[rows])  # gamma for a one-step sample, gamma^n for n steps
        ret = reward + discount * np.where(terminal, data.last_rewards[rows] / (1.0 - gamma), q_next)
    return q_sa + alpha * (ret - q_sa)


__all__ = ["AggregatedDataset", "InputCodes", "q_learning_targets"]
