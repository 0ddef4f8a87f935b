"""What SB3 users expect of the planners: get_parameters / set_parameters carry the learned
Q-functions, an agent's Q-function is one call away, TensorBoard runs are named after the
algorithm (read back from the event files)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import qcp_envs  # noqa: F401
from baselines import make_agent
from qcp_agents import QCP
from qcp_agents.metrics import TAGS
from qcp_agents.q_functions import GMRQFunction, MLPQFunction

SMALL = dict(policy_steps=3, n_simulations=6, rollout={"length": 3})
GAME = "qcp/CoopNav-3-v0"


def trained(policy="GMMPolicy", seed=0, **kwargs):
    model = QCP(policy, gym.make(GAME), seed=seed, **{**SMALL, **kwargs})
    model.learn(6)
    return model


def observations(n=6):
    return np.stack([gym.make(GAME).reset(seed=s)[0] for s in range(n)]).astype(np.float64)


@pytest.mark.parametrize("policy, q_class", [("GMMPolicy", GMRQFunction), ("MlpPolicy", MLPQFunction)])
def test_get_parameters_carry_the_learned_q_functions(policy, q_class):
    model = trained(policy, policy_kwargs={"max_steps": 30, "min_steps": 10} if policy == "MlpPolicy" else None)
    params = model.get_parameters()
    assert set(params) == {"policy"} and set(params["policy"]) == {"q_functions.0", "q_functions.1", "q_functions.2"}
    assert params["policy"]["q_functions.0"]["q_function_class"] == q_class.__name__
    assert params["policy"]["q_functions.0"]["n_samples_fitted"] > 0

    fresh = QCP(policy, gym.make(GAME), seed=1, **SMALL)
    obs = observations()
    assert not np.array_equal(fresh.q_function(0).predict(obs)[0], model.q_function(0).predict(obs)[0])
    fresh.set_parameters(params)
    for j in range(3):
        for a, b in zip(fresh.q_function(j).predict(obs), model.q_function(j).predict(obs)):
            np.testing.assert_array_equal(a, b)
    assert np.array_equal(fresh.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])


def test_parameters_are_a_copy_and_load_from_a_saved_file(tmp_path):
    model = trained()
    obs = observations()
    before = model.q_function(1).predict(obs)[0]
    params = model.get_parameters()
    params["policy"]["q_functions.1"]["n_samples_fitted"] = 0  # the copy, not the agent
    assert np.array_equal(model.q_function(1).predict(obs)[0], before)

    model.save(tmp_path / "qcp")
    fresh = QCP("GMMPolicy", gym.make(GAME), seed=3, **SMALL)
    fresh.set_parameters(tmp_path / "qcp.zip")
    assert np.array_equal(fresh.q_function(1).predict(obs)[0], before)


def test_set_parameters_partial_and_bad_input():
    model, other = trained(seed=0), trained(seed=5)
    obs = observations()
    keep = other.q_function(0).predict(obs)[0]
    one = {"policy": {"q_functions.2": model.get_parameters()["policy"]["q_functions.2"]}}
    with pytest.raises(ValueError, match="missing"):
        other.set_parameters(one)
    other.set_parameters(one, exact_match=False)
    assert np.array_equal(other.q_function(2).predict(obs)[0], model.q_function(2).predict(obs)[0])
    assert np.array_equal(other.q_function(0).predict(obs)[0], keep)
    with pytest.raises(ValueError, match="get_parameters"):
        other.set_parameters({"critic": {}})
    mlp = QCP("MlpPolicy", gym.make(GAME), seed=0, **SMALL)
    with pytest.raises(ValueError, match="cannot load a GMRQFunction"):
        mlp.set_parameters(model.get_parameters())
    door = QCP("GMMPolicy", gym.make("qcp/DoorPassing-v1"), seed=0, **SMALL)
    with pytest.raises(ValueError, match="unexpected .'q_functions.2'."):
        door.set_parameters(model.get_parameters())
    first = {"policy": {"q_functions.0": model.get_parameters()["policy"]["q_functions.0"]}}
    # CoopNav-3's robots see their 2-d offset, the door's robots a 6-d view (afterstate inputs)
    with pytest.raises(ValueError, match=r"GMRQFunction\(n_features=2, n_actions=1\) state into a "
                                         r"GMRQFunction\(n_features=6"):
        door.set_parameters(first, exact_match=False)


def test_q_function_of_an_agent_by_name_or_index():
    model = trained()
    assert model.q_function("robot_1").approximator is model.q_function(1).approximator is model.policy.q_functions[1]
    mean, var = model.q_function("robot_0").predict(observations(4))
    assert mean.shape == var.shape == (4, 5) and np.all(var > 0)
    greedy = model.predict(observations(4), deterministic=True)[0]
    assert np.array_equal(greedy[:, 0], mean.argmax(axis=1))
    with pytest.raises(ValueError, match=r"unknown agent 'robot_7'; the agents are \['robot_0'"):
        model.q_function("robot_7")
    with pytest.raises(ValueError, match=r"index in \[0, 2\]"):
        model.q_function(3)


@pytest.mark.parametrize("name, run", [("qcp", "QCP_1"), ("vanilla-uct", "VanillaUCT_1"), ("dqn", "DQN_1")])
def test_tensorboard_runs_are_named_after_the_algorithm(tmp_path, name, run):
    tiny = SMALL if name != "dqn" else dict(learning_starts=10, buffer_size=100, batch_size=8, log_every=20)
    agent = make_agent(name, GAME, seed=0, tensorboard_log=str(tmp_path), **tiny)
    agent.learn(6 if name != "dqn" else 40)
    assert [p.name for p in tmp_path.iterdir()] == [run]
    acc = EventAccumulator(str(tmp_path / run))
    acc.Reload()
    assert TAGS["normalized_reward"] in acc.Tags()["scalars"]
