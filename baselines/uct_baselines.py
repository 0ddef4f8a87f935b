"""The paper's comparators (Sec. IV): Q-CP's loop and UCT core with another expansion rule each."""

from __future__ import annotations

from typing import Any

from qcp_agents.planner import UCTPlanner
from qcp_agents.policies import QPolicy
from qcp_agents.expansion import AllActions, EpsilonGreedySearch, ExpansionRule, OneRandomAction


class VanillaUCT(UCTPlanner):
    """vanilla-UCT: the standard UCT that expands every action of the agent at every node."""

    def _make_rule(self) -> ExpansionRule:
        return AllActions()


class RandomUCT(UCTPlanner):
    """random-UCT: at each step of the search only one randomly drawn action is expanded."""

    def _make_rule(self) -> ExpansionRule:
        return OneRandomAction()


class TDSearch(UCTPlanner):
    """TD-search (Silver, Sutton and Mueller 2012): values learned by temporal differences from
    simulated episodes with the same approximator as Q-CP, an epsilon-greedy simulation policy and
    no upper confidence bounds; the comparison with Q-CP isolates the search.

    :param search_epsilon: exploration rate of the epsilon-greedy simulation policy.
    """

    def __init__(self, policy: str | type[QPolicy], env, *, search_epsilon: float = 0.1,
                 _init_setup_model: bool = True, **kwargs: Any) -> None:
        EpsilonGreedySearch(search_epsilon)  # validate before the set-up
        self.search_epsilon = search_epsilon
        super().__init__(policy, env, _init_setup_model=_init_setup_model, **kwargs)

    def _make_rule(self) -> ExpansionRule:
        return EpsilonGreedySearch(self.search_epsilon)
