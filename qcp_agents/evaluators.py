"""Leaf valuation for the UCT search: what a state the search reaches is worth to the agent it
plans for. Like OpenSpiel's MCTS ``Evaluator``, an evaluator is an object the search is given
(``UCTSearch(model, config, rule, evaluator=...)``) or builds from its config
(:class:`RolloutEvaluator`, the paper's M epsilon-greedy roll-outs, step 2c).

Success is absorbing here as in the tree: a terminal state reached with reward ``r`` is worth
``r / (1 - gamma)``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from qcp_agents.config import ROLLOUT_TAILS
from qcp_envs.checks import check_choice, check_positive_int, check_probability
from qcp_envs.core import Scenario



class TeamPolicy(Protocol):
    """What the search needs from the learned policies (see :class:`qcp_agents.policies.QPolicy`)."""

    n_agents: int
    n_actions: int

    def q_values(self, agent: int, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def all_q_values(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def all_q_means(self, features: np.ndarray) -> np.ndarray: ...

    def epsilon_greedy(self, features: np.ndarray, rng: np.random.Generator, epsilon: float) -> np.ndarray: ...


class Evaluator:
    """Values a batch of leaf states, each for its own agent."""

    def evaluate(self, states: np.ndarray, features: np.ndarray, agents: list[int], policy: TeamPolicy,
                 rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """The value of each of ``K`` states (``(K, state_dim)``, their features ``(K, F)``) for
        ``agents[k]``, and the model steps each valuation took: ``(K,)`` each."""
        raise NotImplementedError


class RolloutEvaluator(Evaluator):
    """The mean discounted return of ``n_rollouts`` (M) roll-outs from the state, every agent
    epsilon-greedy on its Q-hat (the paper's step 2c), each at most ``rollout_length`` steps; all
    ``K x M`` roll-outs step as one batch. ``tail="value"`` adds, to a roll-out cut by the cap,
    ``gamma^L max_a Q-hat(s_L, a)`` of the leaf's agent: the learned estimate of the rest of the
    paper's roll-out "until a terminal state"."""

    def __init__(self, model: Scenario, n_rollouts: int = 3, rollout_length: int = 8, gamma: float = 0.8,
                 epsilon: float = 0.1, tail: str = "none") -> None:
        self.model = model
        self.n_rollouts = check_positive_int("n_rollouts", n_rollouts)
        self.rollout_length = check_positive_int("rollout_length", rollout_length)
        self.gamma = check_probability("gamma", gamma)
        if self.gamma >= 1.0:
            raise ValueError(f"gamma must be < 1 (success is valued r / (1 - gamma)), got {gamma}")
        self.epsilon = check_probability("epsilon", epsilon)
        self.tail = check_choice("rollout_tail", tail, ROLLOUT_TAILS, ROLLOUT_TAILS)
        self._terminal_scale = 1.0 / (1.0 - gamma)

    def evaluate(self, states, features, agents, policy, rng, visited=None):
        """``visited``: optional, one :class:`~qcp_agents.uct.VisitedKeys` per state, given the
        keys of every state its roll-outs reach (the terminal ones too); it changes no draw."""
        m = self.n_rollouts
        states = np.repeat(states, m, axis=0)
        features = np.repeat(features, m, axis=0)
        total = np.zeros(len(states))
        steps = np.zeros(len(states), dtype=np.int64)
        alive = np.arange(len(states))
        discount = 1.0
        for _ in range(self.rollout_length):
            actions = policy.epsilon_greedy(features, rng, self.epsilon)
            step = self.model.step_batch(states, actions, rng)
            steps[alive] += 1
            total[alive] += discount * np.where(step.terminated, step.rewards * self._terminal_scale, step.rewards)
            discount *= self.gamma
            going = ~step.terminated
            if not going.any():
                if visited is not None:
                    self._visit(visited, alive, going, step.states, None)
                alive = alive[:0]
                break
            before = alive
            alive, states = alive[going], step.states[going]
            features = self.model.features(states)
            if visited is not None:
                self._visit(visited, before, going, step.states, features)
        if self.tail == "value" and len(alive):  # cut by the cap: the learned value of the rest
            owner = np.repeat(np.asarray(agents), m)[alive]
            q = policy.all_q_means(features)
            total[alive] += discount * q[np.arange(len(alive)), owner].max(axis=1)
        per_state = total.reshape(-1, m)
        value = per_state[:, 0].copy()
        for i in range(1, m):  # in roll-out order, as the compiled search adds them
            value += per_state[:, i]
        return value / m, steps.reshape(-1, m).sum(axis=1)

    def _visit(self, visited, rows, going, states, going_features) -> None:
        """Give each roll-out's owner (``visited[row // M]``) the key of the state its step
        reached: the continuing ones from their features (``going_features``), the ended ones
        from features computed for them alone (the values the search uses stay as they were)."""
        keys = np.empty((len(rows), self.model.n_features), dtype=np.int64)
        if going_features is not None:
            keys[going] = self.model.feature_keys(going_features)
        if not going.all():
            keys[~going] = self.model.feature_keys(self.model.features(states[~going]))
        m = self.n_rollouts
        for row, key in zip(rows.tolist(), keys):
            visited[row // m].add(key.tobytes())
