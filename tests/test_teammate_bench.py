"""benchmarks.teammate_bench: the fixed models it puts in place of the learned values inside a
search, and its refusal of evaluation seeds."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import qcp_envs  # noqa: F401
from baselines import make_agent
from benchmarks import teammate_bench
from benchmarks.teammate_bench import ModelledTeam


@pytest.fixture(scope="module")
def trained():
    agent = make_agent("vanilla-uct", "qcp/CoopNav-3-v0", seed=0, policy_steps=2, n_simulations=8)
    agent.learn(total_timesteps=4)
    env = gym.make("qcp/CoopNav-3-v0")
    features = np.stack([env.reset(seed=s)[0] for s in range(5)])
    return agent, features


def test_fixed_teammates_and_zero_prior_replace_only_their_part(trained):
    agent, features = trained
    learned_mean, learned_var = agent.policy.all_q_values(features)
    team = ModelledTeam(agent.policy, agent.game, 1, "first", "q-hat", "zero", np.random.default_rng(0))
    mean, var = team.all_q_values(features)
    assert np.all(mean[:, [0, 2]].argmax(axis=2) == 0)  # the teammates: action 0
    assert np.all(mean[:, 1] == 0.0) and np.all(np.isinf(var[:, 1]))  # the searcher: no prior, all admitted
    assert np.array_equal(var[:, [0, 2]], learned_var[:, [0, 2]])
    kept = ModelledTeam(agent.policy, agent.game, 1, "q-hat", "q-hat", "q-hat", np.random.default_rng(0))
    assert np.array_equal(kept.all_q_values(features)[0], learned_mean)


def test_fixed_rollouts_take_the_model_action_but_for_the_epsilon_draws(trained):
    agent, features = trained
    team = ModelledTeam(agent.policy, agent.game, 0, "q-hat", "idle", "q-hat", np.random.default_rng(0))
    assert np.all(team.epsilon_greedy(features, np.random.default_rng(1), 0.0) == agent.game.idle_action)
    explored = team.epsilon_greedy(np.repeat(features, 200, axis=0), np.random.default_rng(1), 0.5)
    assert 0.3 < np.mean(explored != agent.game.idle_action) < 0.6  # half explore, 1/A of those hit idle


def _an_evaluation_seed() -> int:
    from eval.configs import PAPER_CONFIG, load_experiment, seed_sets

    return seed_sets(load_experiment(PAPER_CONFIG))["evaluation"][0]


def test_bad_models_and_evaluation_seeds_are_refused(trained):
    agent, _ = trained
    with pytest.raises(ValueError, match="teammates model must be one of"):
        ModelledTeam(agent.policy, agent.game, 0, "greedy", "q-hat", "q-hat", np.random.default_rng(0))
    with pytest.raises(SystemExit, match="only tuning seeds"):
        teammate_bench.main(["--game", "door", "--seeds", str(_an_evaluation_seed())])
