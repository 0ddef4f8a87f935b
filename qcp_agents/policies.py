"""Team policies: one learned Q-function per agent, greedy (the policy pi_j) or epsilon-greedy
(teammates and roll-outs inside a search).

The name given to an agent (``QCP("GMMPolicy", env)``) picks the approximator: ``"GMMPolicy"``
is the paper's Gaussian Mixture Regression, ``"MlpPolicy"`` a small torch Q-network ensemble.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from qcp_agents.q_functions import GMRQFunction, MLPQFunction, QFunction


class QPolicy:
    """The agents' Q-functions ``Q-hat_j`` and the greedy policies ``pi_j(s) = argmax_a Q-hat_j(s, a)``.

    :param n_agents, n_features, n_actions: the game's sizes.
    :param seed: seeds agent ``j``'s approximator with ``seed + j``.
    :param q_function_kwargs: keyword arguments of the approximator class.
    """

    q_function_class: type[QFunction] = QFunction

    def __init__(self, n_agents: int, n_features: int, n_actions: int, seed: int | None = None,
                 **q_function_kwargs: Any) -> None:
        self.n_agents, self.n_features, self.n_actions = n_agents, n_features, n_actions
        self.q_function_kwargs = dict(q_function_kwargs)
        self.q_functions = [
            self.q_function_class(n_features, n_actions, seed=None if seed is None else seed + j, **q_function_kwargs)
            for j in range(n_agents)
        ]

    def q_values(self, agent: int, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of ``Q-hat_agent(s, .)`` for a batch, each ``(B, A)``."""
        return self.q_functions[agent].predict(features)

    #: cached states at most; the cache is dropped when full or when a Q-function is refit
    cache_size = 50_000  # about 25 MB for 3 agents x 5 actions

    def all_q_values(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance for every agent, each ``(B, n_agents, A)``.

        Searches ask for the same states again and again (roll-outs revisit them, blocked moves
        repeat them) while ``Q-hat`` is fixed, so answers are cached by the exact feature bytes
        until the next :meth:`fit` (runs stay deterministic: the cache fills in the same order).
        """
        entries = self._lookup(features)
        if len(entries) == 1:
            return entries[0][0][None], entries[0][1][None]
        return np.stack([e[0] for e in entries]), np.stack([e[1] for e in entries])

    def _lookup(self, features: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """``(mean (n, A), variance (n, A), greedy joint action (n,))`` per row, cached."""
        features = np.ascontiguousarray(features, dtype=np.float64)
        cache = self.__dict__.setdefault("_cache", {})
        keys = [row.tobytes() for row in features]
        missing = [i for i, k in enumerate(keys) if k not in cache]
        if missing:
            if len(cache) + len(missing) > self.cache_size:
                cache.clear()
            pairs = [q.predict(features[missing]) for q in self.q_functions]
            mean = np.stack([m for m, _ in pairs], axis=1)
            var = np.stack([v for _, v in pairs], axis=1)
            greedy = mean.argmax(axis=2)
            for j, i in enumerate(missing):
                cache[keys[i]] = (mean[j], var[j], greedy[j])
        return [cache[k] for k in keys]

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state.pop("_cache", None)  # derived, rebuilt on demand
        return state

    def greedy(self, features: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """Joint greedy action ``(B, n_agents)``. Ties go to the lowest index, or to a uniform
        choice among the tied actions when ``rng`` is given (so an untrained team still moves)."""
        mean, _ = self.all_q_values(features)
        if rng is None:
            return mean.argmax(axis=2)
        best = mean >= mean.max(axis=2, keepdims=True) - 1e-12
        noise = rng.random(best.shape)
        return np.where(best, noise, -1.0).argmax(axis=2)

    def epsilon_greedy(self, features: np.ndarray, rng: np.random.Generator, epsilon: float) -> np.ndarray:
        actions = np.array([e[2] for e in self._lookup(features)])
        explore = rng.random(actions.shape) < epsilon
        if explore.any():
            actions = np.where(explore, rng.integers(0, self.n_actions, actions.shape), actions)
        return actions

    def state_dict(self) -> dict[str, dict]:
        """``{"q_functions.j": agent j's QFunction.state_dict()}`` (what ``get_parameters`` returns)."""
        return {f"q_functions.{j}": q.state_dict() for j, q in enumerate(self.q_functions)}

    def load_state_dict(self, state: dict[str, dict], strict: bool = True) -> None:
        """Load :meth:`state_dict`'s output; with ``strict=False`` only the agents it holds."""
        expected = {f"q_functions.{j}" for j in range(self.n_agents)}
        unexpected, missing = sorted(set(state) - expected), sorted(expected - set(state))
        if unexpected or (strict and missing):
            raise ValueError(f"the policy's parameters are {sorted(expected)}; got unexpected {unexpected}, "
                             f"missing {missing if strict else []}")
        for key, q_state in state.items():
            self.q_functions[int(key.rsplit(".", 1)[1])].load_state_dict(q_state)
        self.__dict__.pop("_cache", None)

    def fit(self, agent: int, features: np.ndarray, actions: np.ndarray, targets: np.ndarray) -> None:
        self.q_functions[agent].fit(features, actions, targets)
        self.__dict__.pop("_cache", None)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_agents={self.n_agents}, q_function={self.q_functions[0]!r})"


class GMMPolicy(QPolicy):
    """The paper's approximator: Gaussian Mixture Regression over the aggregated samples."""

    q_function_class = GMRQFunction


class MlpPolicy(QPolicy):
    """A small torch Q-network ensemble fitted on the same samples (the paper's future work)."""

    q_function_class = MLPQFunction
