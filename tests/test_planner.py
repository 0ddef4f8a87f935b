"""The planner's surface (qcp_agents.planner, qcp_agents.config): the paper's parameters as flat
keywords, the rest as typed settings, clear errors for earlier releases' keywords, and model files
of the earlier format loaded with the behaviour they were saved with (or refused)."""

from __future__ import annotations

import json
import pathlib

import gymnasium as gym
import numpy as np
import pytest

import qcp_envs  # noqa: F401
from baselines import make_agent
from qcp_agents import QCP
from qcp_agents.config import AdmissionConfig, LearningConfig, RolloutConfig
from qcp_agents.serialization import ModelFileError

DATA = pathlib.Path(__file__).parent / "data"


def test_the_paper_s_parameters_are_flat_keywords_with_the_paper_s_values():
    agent = QCP("MlpPolicy", "qcp/CoopNav-3-v0", seed=0)
    cfg = agent.search_config
    assert (cfg.horizon, cfg.n_rollouts, cfg.exploration, cfg.gamma) == (4, 3, 0.7, 0.8)  # H, M, C, gamma
    assert (agent.alpha, agent.lambda_0, agent.eps_admissible) == (0.2, 0.5, 0.3)
    # the settings the paper does not name default to the experiment's (docs/algorithm.md)
    assert cfg.n_simulations == 32 and agent.learning.refit == "step"


def test_a_bare_search_config_is_the_planners_default_search():
    """SearchConfig's own defaults (what a UCTSearch built by hand gets) are the planners' keyword
    defaults, so neither docstring can say one number while the other runs another."""
    import dataclasses
    import inspect

    from qcp_agents.planner import UCTPlanner
    from qcp_agents.uct import SearchConfig

    params = inspect.signature(UCTPlanner.__init__).parameters
    planner = {k: params[k].default for k in UCTPlanner.SEARCH_KEYWORDS}
    planner.update(rollout_length=RolloutConfig().length, rollout_tail=RolloutConfig().tail,
                   samples=LearningConfig().samples)
    assert dataclasses.asdict(SearchConfig()) == planner


def test_settings_objects_come_as_objects_or_dicts_and_reach_the_search():
    agent = QCP("MlpPolicy", "qcp/CoopNav-3-v0", seed=0, rollout={"length": 5, "tail": "value"},
                learning=LearningConfig(samples="tree"), admission={"threshold": "max"})
    assert agent.rollout == RolloutConfig(length=5, tail="value") and agent.learning.samples == "tree"
    assert (agent.search_config.rollout_length, agent.search_config.rollout_tail) == (5, "value")
    assert agent.search_config.samples == "tree" and agent.rule.threshold == "max"
    assert agent.admission == AdmissionConfig(threshold="max")


@pytest.mark.parametrize("kwargs, message", [
    ({"n_steps": 3}, "'n_steps' is now policy_steps"),
    ({"learning_rate": 0.1}, "'learning_rate' is now alpha"),
    ({"threshold": "max"}, r"'threshold' is now admission=\{'threshold': ...\}"),
    ({"refit": "step"}, r"'refit' is now learning=\{'refit': ...\}"),
    ({"tree_epsilon": 0.1}, "'tree_epsilon' was removed .* 0.0, which is now fixed"),
    ({"horizn": 3}, "'horizn'.*[Dd]id you mean 'horizon'"),
])
def test_an_earlier_keyword_says_where_it_went(kwargs, message):
    with pytest.raises(TypeError, match=message):
        QCP("MlpPolicy", "qcp/CoopNav-3-v0", **kwargs)
    with pytest.raises(ValueError, match=message):  # the factory (YAML configs, --set) says the same
        make_agent("qcp", "qcp/CoopNav-3-v0", **kwargs)


@pytest.mark.parametrize("kwargs, message", [
    ({"learning": {"refit": "never"}}, "refit must be one of 'step'"),
    ({"learning": {"samples": "best"}}, "samples must be one of 'tried' .*'tree' .*got 'best'"),
    ({"rollout": {"length": 0}}, "rollout length must be an integer >= 1"),
    ({"admission": {"treshold": "max"}}, "unknown admission field 'treshold'. Did you mean 'threshold'"),
    ({"admission": "max"}, "admission must be an AdmissionConfig or a dict of its fields"),
])
def test_bad_settings_name_what_is_allowed(kwargs, message):
    with pytest.raises(ValueError, match=message):
        QCP("MlpPolicy", "qcp/CoopNav-3-v0", **kwargs)


def test_a_registered_dict_is_updated_not_replaced_by_an_override():
    agent = make_agent("qcp-q0", "qcp/CoopNav-3-v0", learning={"refit": "iteration"})
    assert agent.learning == LearningConfig(refit="iteration", learn_values=False)
    with pytest.raises(ValueError, match="'qcp-q0' registers learning=.*pass learning as a dict"):
        make_agent("qcp-q0", "qcp/CoopNav-3-v0", learning=LearningConfig(refit="search"))  # would lose the ablation


def test_load_checks_its_overrides_as_the_constructor_does(tmp_path):
    agent = QCP("MlpPolicy", gym.make("qcp/CoopNav-3-v0"), seed=0, policy_steps=2, n_simulations=3,
                policy_kwargs={"max_steps": 20, "min_steps": 5})
    agent.save(tmp_path / "agent.zip")
    loaded = QCP.load(tmp_path / "agent.zip", learning={"refit": "iteration"}, horizon=6, gamma=0.5)
    assert loaded.learning.refit == "iteration" and loaded.horizon == loaded.search_config.horizon == 6
    assert loaded.gamma == loaded.search_config.gamma == 0.5
    with pytest.raises(TypeError, match="'n_steps' is now policy_steps"):
        QCP.load(tmp_path / "agent.zip", n_steps=3)
    with pytest.raises(ValueError, match="refit must be one of"):
        QCP.load(tmp_path / "agent.zip", learning={"refit": "never"})


def test_a_format_2_file_loads_with_the_behaviour_it_was_saved_with():
    """tests/data/qcp_format2.zip was written by the format-2 code (commit 19a6189) with
    ``n_steps=2, rollout_length=2, refit="step", samples="tree", threshold="max"``; the JSON beside
    it holds what that agent predicted and planned."""
    expected = json.loads((DATA / "qcp_format2.json").read_text())
    agent = QCP.load(DATA / "qcp_format2.zip")
    assert agent.policy_steps == 2 and agent.rollout == RolloutConfig(length=2)
    assert agent.learning == LearningConfig(samples="tree", refit="step")
    assert agent.admission.threshold == "max" and agent.eps_admissible == 0.2
    assert agent.num_timesteps == expected["num_timesteps"]
    probe = np.array(expected["probe_features"])
    # float32 rounding: since the compiled forward pass (issue 24) every sum runs in index order
    np.testing.assert_allclose(agent.policy.q_values(0, probe)[0], expected["q_values_agent0"], rtol=1e-6)
    action = agent.plan(np.array(expected["plan_state"]), np.random.default_rng(7))
    assert action.tolist() == expected["plan_action"]
    agent.learn(2, reset_num_timesteps=False)  # and it goes on learning in today's format
    assert agent.num_timesteps == expected["num_timesteps"] + 2


def test_a_format_3_file_loads_with_its_history_under_today_s_metric_names():
    """tests/data/qcp_format3.zip was written by the format-3 code (commit 927f3c4), before issue
    36 renamed the metrics; the JSON beside it holds its history and what it predicted and planned."""
    expected = json.loads((DATA / "qcp_format3.json").read_text())
    agent = QCP.load(DATA / "qcp_format3.zip")
    assert agent.num_timesteps == expected["num_timesteps"]
    for entry, old in zip(agent.history, expected["history"]):
        assert entry["expanded_states"] == old["explored_states"]
        assert entry["new_expanded_states"] == old["new_states"]
        assert entry["simulator_transitions"] == old["simulator_steps"]
        assert np.isnan(entry["distinct_states"]) and np.isnan(entry["cpu_seconds"])  # not counted then
    assert len(agent.distinct) == expected["explored"]  # the expanded successors it kept: the count goes on
    probe = np.array(expected["probe_features"])
    np.testing.assert_allclose(agent.policy.q_values(0, probe)[0], expected["q_values_agent0"], rtol=1e-6)
    assert agent.plan(np.array(expected["plan_state"]), np.random.default_rng(7)).tolist() == expected["plan_action"]
    agent.learn(2, reset_num_timesteps=False)
    assert agent.history[-1]["simulator_transitions"] > expected["history"][-1]["simulator_steps"]
    assert agent.history[-1]["distinct_states"] >= expected["explored"]


def test_a_format_2_file_that_used_a_removed_knob_is_refused_with_the_format():
    with pytest.raises(ModelFileError, match=r"format-2 planner .* tree_epsilon=0.1.* formats 3 and 4"):
        QCP.load(DATA / "qcp_format2_tree_epsilon.zip")


def test_today_s_file_round_trips_its_settings(tmp_path):
    agent = QCP("MlpPolicy", gym.make("qcp/CoopNav-3-v0"), seed=0, policy_steps=2, n_simulations=3,
                rollout={"length": 2}, learning={"samples": "tree"}, admission={"delta": "variance"},
                policy_kwargs={"max_steps": 20, "min_steps": 5})
    agent.learn(2)
    agent.save(tmp_path / "agent.zip")
    loaded = QCP.load(tmp_path / "agent.zip")
    assert (loaded.rollout, loaded.learning, loaded.admission) == (agent.rollout, agent.learning, agent.admission)
    assert loaded.search_config == agent.search_config


def test_an_earlier_release_s_keywords_upgrade_to_the_same_settings():
    from qcp_agents.migration import upgrade_keywords

    old = {"n_steps": 5, "n_simulations": 32, "refit": "step", "samples": "tree", "rollout_length": 4,
           "threshold": "max", "tree_epsilon": 0.0, "eps_admissible": 0.2}
    assert upgrade_keywords(old) == {"policy_steps": 5, "n_simulations": 32, "rollout": {"length": 4},
                                     "learning": {"refit": "step", "samples": "tree"},
                                     "admission": {"threshold": "max"}, "eps_admissible": 0.2}
    # a complete set of an old planner's keywords keeps that release's defaults for what changed
    assert upgrade_keywords({"n_steps": 5}, pin_earlier_defaults=True) == {
        "policy_steps": 5, "n_simulations": 24, "learning": {"refit": "iteration"}}
    with pytest.raises(ValueError, match="tree_epsilon=0.1: a removed setting"):
        upgrade_keywords({"tree_epsilon": 0.1})
    agent = QCP("MlpPolicy", "qcp/CoopNav-3-v0", **upgrade_keywords(old))
    assert agent.learning == LearningConfig(samples="tree", refit="step") and agent.rollout.length == 4


def test_executed_returns_add_every_executed_step_with_its_return_along_the_episode():
    agent = QCP("MlpPolicy", gym.make("qcp/DoorPassing-v1"), seed=1, policy_steps=4, n_simulations=3,
                rollout={"length": 2}, learning={"executed_returns": 4}, policy_kwargs={"max_steps": 20, "min_steps": 5})
    agent.learn(8)
    checked = 0
    for data in agent.datasets:
        for iteration in (1, 2):
            mine = data.iterations == iteration
            tail = np.flatnonzero(mine)[-4:]  # an iteration's executed steps come last, in order
            steps, returns = data.steps[tail], data.rewards[tail]
            if data.next_terminal[tail].any():  # a crossing in 4 steps (the optimal one takes 11.2 on average)
                continue
            assert steps.tolist() == [4, 3, 2, 1]  # Monte-Carlo returns of the iteration's 4 steps
            assert (data.last_rewards[tail] == returns[-1]).all()  # each return ends with the last step's reward
            rewards = returns - agent.gamma * np.append(returns[1:], 0.0)  # r_t = G_t - gamma G_{t+1}
            assert ((rewards >= -1e-9) & (rewards <= 1 + 1e-9)).all()  # each a step's reward of the door, in [0, 1]
            assert (data.next_features[tail] == data.next_features[tail[-1]]).all()  # one bootstrap state
            checked += 1
    assert checked >= 1
    plain = QCP("MlpPolicy", gym.make("qcp/DoorPassing-v1"), seed=1, policy_steps=4, n_simulations=3,
                rollout={"length": 2}, policy_kwargs={"max_steps": 20, "min_steps": 5})
    plain.learn(4)
    assert (plain.datasets[0].steps == 1).all() and len(plain.datasets[0]) < len(agent.datasets[0])


def test_qcp_q0_is_value_free_uct():
    """With ``Q-hat = 0`` Q-CP's rule admits every action at every node, the prior is 0 and every
    teammate is modelled as taking action 0: qcp-q0's search is vanilla-UCT's without learned
    values, the experiment's value-free search (docs/baselines.md)."""
    agent = make_agent("qcp-q0", "qcp/CoopNav-3-v0", seed=0, policy_steps=2, n_simulations=8)
    agent.learn(total_timesteps=6)  # three iterations: lambda has grown, the datasets hold samples
    env = gym.make("qcp/CoopNav-3-v0")
    for seed in range(3):
        env.reset(seed=seed)
        for result in agent.search(env.unwrapped.state, np.random.default_rng(seed)):
            assert np.all(result.root.prior == 0.0)
            assert sorted(np.asarray(result.root.admissible).tolist()) == list(range(agent.game.n_actions))
            assert np.all(result.root.team_greedy == 0)
