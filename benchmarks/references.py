"""The reference action sets the diagnosis benchmarks judge a search or a Q-hat by: the exact
optimum where one exists (CoopNav-3, the door), else the experiment's stated reference search (the
hand-over). Shared by :mod:`benchmarks.failure_bench` and :mod:`benchmarks.ranking_bench`."""

from __future__ import annotations

import numpy as np


def optimal_first_actions(game, states: np.ndarray, agent: int = 0, optimal=None) -> np.ndarray:
    """``(B, A)`` bool: the actions of ``agent`` that belong to an exact optimal joint action
    (``optimal``: a :class:`~qcp_envs.optimal.OptimalPolicy` to reuse, gamma = 0.8 by default)."""
    from qcp_envs.optimal import OptimalPolicy

    optimal = OptimalPolicy(game, gamma=0.8) if optimal is None else optimal
    out = np.zeros((len(states), game.n_actions), dtype=bool)
    for i, state in enumerate(states):
        sol, row = optimal.locate(state)
        q = sol.q[row].reshape((game.n_actions,) * game.n_agents)
        q = np.moveaxis(q, agent, 0).reshape(game.n_actions, -1).max(axis=1)
        out[i] = q >= q.max() - 1e-9
    return out


#: a reference-search action is a reference action when visited at least this share of the most visited's
REFERENCE_SHARE = 0.5


class ExactReference:
    """Robot ``j``'s actions in any optimal joint action at a state (value iteration)."""

    name = "exact optimum"

    def __init__(self, game, gamma: float) -> None:
        from qcp_envs.optimal import OptimalPolicy

        self.game = game
        self.optimal = OptimalPolicy(game, gamma=gamma)

    def actions(self, state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return np.concatenate([optimal_first_actions(self.game, state[None], agent, self.optimal)
                               for agent in range(self.game.n_agents)])


class SearchReference:
    """The actions an untrained high-budget search visits most (the hand-over's stated reference)."""

    def __init__(self, agent) -> None:
        self.agent = agent
        self.name = (f"untrained {agent.rule.name} search, {agent.search_config.n_simulations} simulations "
                     f"(actions visited >= {REFERENCE_SHARE:g} x the most visited)")

    def actions(self, state: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return self.search(state, rng)[0]

    def search(self, state: np.ndarray, rng: np.random.Generator):
        """``(sets (n_agents, A) bool, the search's results)``: each robot's reference actions and
        the searches that chose them (whose root actions play the reference's own episode)."""
        results = self.agent.search(state, rng)
        counts = np.stack([result.root.counts for result in results])
        return counts >= REFERENCE_SHARE * counts.max(axis=1, keepdims=True), results


def make_reference(config: dict, game_key: str, model):
    from eval.reference import OPTIMAL, _agent, _definition

    definition = _definition(config, game_key)
    if definition is None:
        raise SystemExit(f"game {game_key!r} has no reference in the experiment (reference: in its config)")
    if definition["reference"]["algo"] == OPTIMAL:
        return ExactReference(model, definition["gamma"])
    return SearchReference(_agent(definition))
