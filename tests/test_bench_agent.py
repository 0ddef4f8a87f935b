"""The agent mixin of the SB3 learners (baselines/bench_agent.py): a saved learner loads back (with
an env, without one) and predicts alike; a checkpoint holds its closed window and a resume
restores what the docs promise. (Loading without unpickling: tests/test_safe_loading.py.)"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import qcp_envs  # noqa: F401  (registers the games)
from baselines import get_spec, load_agent, make_agent
from helpers import tiny_learner

ALGOS = ["dqn", "ppo", "ppo-shared"]


@pytest.mark.parametrize("name", ALGOS)
def test_save_load_round_trip(tmp_path, name):
    game = "qcp/CoopNav-3-v0"
    agent = tiny_learner(name, game)
    agent.learn(128)
    agent.save(tmp_path / "agent")
    loaded = load_agent(name, tmp_path / "agent", env=game)
    assert type(loaded) is get_spec(name).agent_class
    rng = np.random.default_rng(0)
    low, high = gym.make(game).observation_space.low, gym.make(game).observation_space.high
    team_obs = rng.integers(low, high + 1, size=(16, len(low))).astype(np.float32)
    np.testing.assert_array_equal(agent.predict_joint(team_obs), loaded.predict_joint(team_obs))
    own_obs = agent.env.reset()
    np.testing.assert_array_equal(agent.predict(own_obs, deterministic=True)[0],
                                  loaded.predict(own_obs, deterministic=True)[0])
    assert loaded.history == agent.history and len(loaded.distinct) == len(agent.distinct)
    loaded.learn(64)  # it can go on learning on the env it was given; history continues
    assert loaded.history[-1]["iteration"] > agent.history[-1]["iteration"]
    # without an env it still predicts
    bare = get_spec(name).agent_class.load(tmp_path / "agent")
    np.testing.assert_array_equal(agent.predict_joint(team_obs), bare.predict_joint(team_obs))


def test_a_learner_checkpoint_holds_its_closed_window_and_resume_restores_what_the_docs_promise(tmp_path):
    """A checkpoint at a window's last step holds that window; a resumed DQN gets back its weights,
    optimizer, counters, exploration schedule, history and explored states (docs/baselines.md,
    "Resume"), and not its replay buffer, so what follows is a continuation, not a replay."""
    from train.checkpoints import Checkpoints

    agent = make_agent("dqn", "qcp/CoopNav-3-v0", seed=3, learning_starts=50, log_every=100)
    agent.learn(200, callback=Checkpoints(100, tmp_path, "dqn"))
    saved = load_agent("dqn", tmp_path / "dqn_200_steps.zip")
    assert [(h["iteration"], h["timesteps"]) for h in saved.history] == [(1, 100), (2, 200)]
    # saved after the gradient step that follows step 200's rollout, not where SB3 calls back for step 200
    assert saved.num_timesteps == agent.num_timesteps == 200 and saved._n_updates == agent._n_updates
    assert saved.exploration_rate == agent.exploration_rate and len(saved.distinct) == len(agent.distinct)
    for a, b in zip(agent.policy.state_dict().values(), saved.policy.state_dict().values()):
        assert torch.equal(a, b)
    assert saved.policy.optimizer.state_dict()["state"].keys() == agent.policy.optimizer.state_dict()["state"].keys()
    assert saved.replay_buffer.size() == 0 < agent.replay_buffer.size()  # documented: not restored
    saved.learn(100, reset_num_timesteps=False)
    assert [h["iteration"] for h in saved.history] == [1, 2, 3] and saved.history[-1]["timesteps"] == 300


def test_a_format_1_learner_file_loads_with_its_history_under_today_s_metric_names():
    """tests/data/dqn_format1.zip was written by the format-1 code (commit 927f3c4), before issue 36
    renamed the metrics: a learner's explored states were already the distinct states it visited."""
    import json
    import pathlib

    data = pathlib.Path(__file__).parent / "data"
    expected = json.loads((data / "dqn_format1.json").read_text())
    agent = load_agent("dqn", data / "dqn_format1.zip")
    assert len(agent.distinct) == expected["explored"]
    assert agent.simulator_transitions == expected["simulator_steps"]
    for entry, old in zip(agent.history, expected["history"]):
        assert entry["distinct_states"] == old["explored_states"]
        assert entry["new_distinct_states"] == old["new_states"]
        assert entry["simulator_transitions"] == old["simulator_steps"]
        assert np.isnan(entry["cpu_seconds"])  # not counted then
    before = agent.num_timesteps
    agent.learn(30, reset_num_timesteps=False)  # SB3 rounds up to whole steps of its n_envs
    assert agent.history[-1]["simulator_transitions"] == expected["simulator_steps"] + agent.num_timesteps - before
    assert agent.history[-1]["distinct_states"] >= expected["explored"]
