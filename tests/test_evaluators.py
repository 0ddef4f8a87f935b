"""Leaf valuation (qcp_agents/evaluators.py): the epsilon-greedy team roll-outs, the Q-hat tail of a
capped roll-out, and an evaluator given to the search in place of the config's."""

from __future__ import annotations

import numpy as np
import pytest

from qcp_agents.evaluators import Evaluator, RolloutEvaluator
from qcp_agents.expansion import AllActions
from qcp_agents.policies import GMMPolicy, MlpPolicy
from qcp_agents.uct import SearchConfig, UCTSearch


def one_robot_game():
    from qcp_envs import coop_nav_3_v0

    return coop_nav_3_v0.team_env(n_agents=2, grid_size=4, slip_prob=0.0).model


def test_rollout_tail_values_the_rest_of_a_capped_rollout_by_q_hat():
    """``tail="value"``: a roll-out cut by the cap adds gamma^L max_a Q-hat(s_L, a) of the leaf's
    agent (here: one that no roll-out ends before the cap)."""
    game = one_robot_game()
    policy = MlpPolicy(2, 8, 5, seed=0)
    rng = np.random.default_rng(0)
    states = game.sample_initial_states(rng, 200)
    feats = game.features(states)
    targets = 0.5 + 0.1 * feats[:, 0]  # a Q-hat that differs between states
    for agent in range(2):
        policy.fit(agent, feats, rng.integers(0, 5, len(feats)), targets)
    far = np.array([[0, 0, 3, 3, 3, 0, 0, 3]], dtype=float)   # nobody reaches a target in 3 steps
    values = {}
    for tail in ("none", "value"):
        evaluator = RolloutEvaluator(game, n_rollouts=2, rollout_length=3, epsilon=0.0, tail=tail)
        values[tail], steps = evaluator.evaluate(far, game.features(far), [0], policy, np.random.default_rng(1))
        assert list(steps) == [2 * 3]  # two roll-outs of three steps
    # the team's greedy roll-out from `far` never terminates: its tail is gamma^3 max_a Q-hat_0(s_3)
    step_rng = np.random.default_rng(1)
    s = far
    for _ in range(3):
        s = game.step_batch(s, policy.greedy(game.features(s)), step_rng).states
    q_end = policy.all_q_values(game.features(s))[0][0, 0].max()
    assert values["value"][0] == pytest.approx(values["none"][0] + 0.8 ** 3 * q_end)
    with pytest.raises(ValueError, match="rollout_tail must be one of 'none'.*'value'"):
        SearchConfig(rollout_tail="q")
    with pytest.raises(ValueError, match="rollout_tail must be one of"):
        RolloutEvaluator(game, tail="q")


def test_a_rollout_takes_at_least_one_step():
    """A leaf is always valued by roll-outs: a cap of 0 (the Q-hat-alone valuation, never measured)
    is refused by the config and by the evaluator."""
    with pytest.raises(ValueError, match="rollout_length must be an integer >= 1"):
        SearchConfig(rollout_length=0)
    with pytest.raises(ValueError, match="rollout_length must be an integer >= 1"):
        RolloutEvaluator(one_robot_game(), rollout_length=0)


def test_a_rollout_ends_at_success_worth_r_over_1_minus_gamma():
    game = one_robot_game()
    near = np.array([[0, 0, 1, 0, 3, 3, 3, 3]], dtype=float)  # robot 0 one step left of its target, robot 1 home
    right = np.array([[3, 0]])  # robot 0 right, robot 1 idle: success
    step = game.step_batch(near, right, np.random.default_rng(0))
    assert step.terminated[0] and step.rewards[0] == 1.0
    policy = GMMPolicy(2, 8, 5, seed=0)
    policy.epsilon_greedy = lambda features, rng, epsilon: np.repeat(right, len(features), axis=0)
    evaluator = RolloutEvaluator(game, n_rollouts=4, rollout_length=5, epsilon=0.0)
    values, steps = evaluator.evaluate(near, game.features(near), [0], policy, np.random.default_rng(0))
    assert values[0] == pytest.approx(1.0 / (1 - 0.8)) and steps[0] == 4  # one step per roll-out, then absorbing


def test_the_search_uses_the_evaluator_it_is_given():
    class Constant(Evaluator):
        """Every leaf is worth 1 and takes no model step."""

        def __init__(self):
            self.calls = 0

        def evaluate(self, states, features, agents, policy, rng):
            self.calls += 1
            return np.ones(len(states)), np.zeros(len(states), dtype=np.int64)

    game = one_robot_game()
    evaluator = Constant()
    search = UCTSearch(game, SearchConfig(n_simulations=5), AllActions(), evaluator=evaluator)
    assert search.evaluator is evaluator
    state = np.array([0, 0, 3, 3, 3, 0, 0, 3], dtype=float)
    result = search.run(state, 0, GMMPolicy(2, 8, 5, seed=0), np.random.default_rng(0))
    assert evaluator.calls == 5  # one batch per simulation
    # no roll-out steps: the root's and its 4 children's expansions (5 successors each), and the
    # outcomes the 4 later simulations redrew on their way to a child
    assert result.nodes_expanded == 5 and result.simulator_steps == 5 * 5 + 4
    default = UCTSearch(game, SearchConfig(n_rollouts=2, rollout_length=3, rollout_tail="value"), AllActions())
    assert isinstance(default.evaluator, RolloutEvaluator)
    assert (default.evaluator.n_rollouts, default.evaluator.rollout_length, default.evaluator.tail) == (2, 3, "value")
