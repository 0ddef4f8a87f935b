"""The UCT baselines through the one factory: names, metrics, save and load (what each expansion
rule makes the search expand: tests/test_expansion.py). (The door-passing claim about TD-search is
an outcome of learning over seeds: the run of record decides it with a paired interval,
eval/claims.py.)"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import qcp_envs  # noqa: F401
from helpers import SUITE_GAME_IDS
from baselines import algorithm_names, load_agent, make_agent
from qcp_envs.metrics import REWARD_CURVES, TAGS

PLANNERS = ["qcp", "vanilla-uct", "random-uct", "td-search"]
SMALL = dict(policy_steps=2, n_simulations=4, rollout={"length": 2})


def test_every_name_of_the_issue_is_registered():
    assert set(PLANNERS + ["dqn", "ppo"]) <= set(algorithm_names())
    with pytest.raises(ValueError, match="unknown algorithm 'mcts'"):
        make_agent("mcts", "qcp/CoopNav-3-v0")


@pytest.mark.parametrize("env_id", SUITE_GAME_IDS)
@pytest.mark.parametrize("name", PLANNERS)
def test_each_planner_learns_on_each_game_and_writes_the_shared_tags(tmp_path, name, env_id):
    agent = make_agent(name, gym.make(env_id), seed=0, tensorboard_log=str(tmp_path), **SMALL)
    agent.learn(4, tb_log_name=name)
    assert agent.iteration == 2 and len(agent.datasets[0]) > 0
    acc = EventAccumulator(str(next(tmp_path.glob(f"{name}_*"))))
    acc.Reload()
    assert set(TAGS.values()) | set(REWARD_CURVES.values()) <= set(acc.Tags()["scalars"])
    agent.save(tmp_path / "agent")
    loaded = load_agent(name, tmp_path / "agent", env=gym.make(env_id))
    obs = np.stack([gym.make(env_id).reset(seed=s)[0] for s in range(5)])
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0], agent.predict(obs, deterministic=True)[0])
