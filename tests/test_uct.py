"""The UCT search (qcp_agents/uct.py): its config, that it finds the obvious step, frees its tree,
and keeps no state of a call (one search object serves nested and concurrent calls)."""

from __future__ import annotations

import gc
import threading
import weakref

import numpy as np
import pytest

from qcp_agents.expansion import AllActions, EpsilonGreedySearch, QCPAdmissible
from qcp_agents.policies import GMMPolicy
from qcp_agents.q_functions import QFunction
from qcp_agents.uct import SearchConfig, UCTSearch


class _PrefersRight(QFunction):
    """Q-hat(s, a) = 1 for "right" (3), 0 otherwise, in every state."""

    def _predict(self, x):
        mean = np.zeros((len(x), self.n_actions))
        mean[:, 3] = 1.0
        return mean, np.full(mean.shape, 1e-6)


class _Wavy(QFunction):
    """A Q-hat that differs between states and actions, computed row by row: the same numbers
    whatever batch a state comes in (so a search's results depend on its own draws alone)."""

    def _predict(self, x):
        mean = np.sin(x.sum(axis=1, keepdims=True) + np.arange(self.n_actions))
        return mean, np.full(mean.shape, 0.05)


def one_robot_game():
    from qcp_envs import coop_nav_3_v0

    return coop_nav_3_v0.team_env(n_agents=2, grid_size=4, slip_prob=0.0).model


def policy_with(q_class) -> GMMPolicy:
    policy = GMMPolicy(2, 8, 5, seed=0)
    for q in policy.q_functions:
        q.__class__, q.n_samples_fitted = q_class, 1
    return policy


def test_config_keeps_only_the_measured_knobs():
    config = SearchConfig()
    assert (config.rollout_length, config.samples) == (8, "tried")
    for removed in ("tree_epsilon", "prior_weight"):  # fixed: greedy teammates, one virtual visit
        with pytest.raises(TypeError, match=removed):
            SearchConfig(**{removed: 0.0})
    with pytest.raises(ValueError, match="samples must be one of 'tried'.*'tree'.*got 'best'"):
        SearchConfig(samples="best")
    with pytest.raises(ValueError, match="exploration"):
        SearchConfig(exploration=-1.0)
    with pytest.raises(ValueError, match="gamma must be < 1"):
        SearchConfig(gamma=1.0)


@pytest.mark.parametrize("rule", [AllActions(), QCPAdmissible(), EpsilonGreedySearch(0.0)])
def test_search_finds_the_step_to_the_target(rule):
    game = one_robot_game()
    # robot 0 at (0,0) with target (1,0): "right" (3) finishes its part; robot 1 is already home
    state = np.array([0, 0, 1, 0, 3, 3, 3, 3], dtype=float)
    policy = GMMPolicy(2, 8, 5, seed=0)
    if isinstance(rule, EpsilonGreedySearch):
        # with epsilon 0 TD-search follows Q-hat alone (an unfitted Q-hat is a tie that a draw
        # breaks): a Q-hat that ranks "right" first must be followed, whatever the generator
        policy = policy_with(_PrefersRight)
    search = UCTSearch(game, SearchConfig(n_simulations=60, rollout_length=2, epsilon=0.0), rule)
    for seed in range(4):
        result = search.run(state, agent=0, policy=policy, rng=np.random.default_rng(seed))
        assert result.root_action == 3, seed
    edge = result.principal_variation[0]
    assert edge.action == 3 and edge.next_terminal and edge.reward == 1.0
    assert result.simulator_steps >= 60  # (TD-search generates only the state it visits: 1 here)
    assert len(set(result.expanded_keys)) >= (1 if rule.expands_selected_only else 2)


def test_search_tree_is_freed_after_the_search():
    game = one_robot_game()
    search = UCTSearch(game, SearchConfig(n_simulations=10), AllActions())
    policy = GMMPolicy(2, 8, 5, seed=0)
    captured = []
    original = search._new_node

    def spy(*args, **kwargs):
        node = original(*args, **kwargs)
        captured.append(weakref.ref(node))
        return node

    search._new_node = spy
    search.run(game.initial_state(np.random.default_rng(0)), 0, policy, np.random.default_rng(0))
    gc.collect()
    assert captured and all(ref() is None for ref in captured)
    assert not any(name in vars(search) for name in ("_policy", "_rng", "_iteration"))  # nothing of the call kept


def _summary(results) -> list:
    """What a search hands back, as plain values to compare."""
    return [(r.root_action, r.simulator_steps, r.nodes_expanded, r.expanded_keys, r.root.counts.tolist(),
             r.root.values.tolist(), [(e.action, e.reward, e.value, e.next_features.tolist()) for e in r.samples])
            for r in results]


def _searches():
    game = one_robot_game()
    states = np.array([[0, 0, 3, 3, 3, 0, 0, 3], [1, 2, 3, 0, 0, 3, 2, 1]], dtype=float)  # no success within H
    config = SearchConfig(n_simulations=20, rollout_length=3)
    return game, states, config, QCPAdmissible(eps_admissible=0.3)


def test_one_search_object_serves_a_call_nested_in_another():
    """A second run() started inside the first (from the policy the first one queries) on the
    same object: both give what two separate objects give."""
    game, states, config, rule = _searches()
    policy = policy_with(_Wavy)
    expected = [_summary(UCTSearch(game, config, rule).run_team(state, policy, np.random.default_rng(k), 2))
                for k, state in enumerate(states)]
    shared = UCTSearch(game, config, rule)
    inner = []

    class Nesting:  # the policy of the outer call: on its third query it runs the inner call
        def __init__(self):
            self.queries = 0

        def __getattr__(self, name):
            return getattr(policy, name)

        def all_q_values(self, features):
            self.queries += 1
            if self.queries == 3:
                inner.append(_summary(shared.run_team(states[1], policy, np.random.default_rng(1), 2)))
            return policy.all_q_values(features)

    outer = _summary(shared.run_team(states[0], Nesting(), np.random.default_rng(0), 2))
    assert inner == [expected[1]] and outer == expected[0]


def test_one_search_object_serves_two_threads():
    game, states, config, rule = _searches()
    policy = policy_with(_Wavy)
    seeds = range(6)
    expected = {seed: _summary(UCTSearch(game, config, rule).run_team(states[seed % 2], policy,
                                                                      np.random.default_rng(seed), 2))
                for seed in seeds}
    shared = UCTSearch(game, config, rule)
    got, start = {}, threading.Barrier(2)

    def worker(mine):
        start.wait()
        for seed in mine:
            got[seed] = _summary(shared.run_team(states[seed % 2], policy, np.random.default_rng(seed), 2))

    threads = [threading.Thread(target=worker, args=(seeds[i::2],)) for i in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert got == expected
