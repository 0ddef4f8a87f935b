"""The UCT baselines through the one factory, and the paper's door-passing claim about TD-search."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import qcp_envs  # noqa: F401
from baselines import algorithm_names, load_agent, make_agent
from qcp_agents.metrics import REWARD_VS_EXPLORED_TAG, TAGS
from qcp_envs.scenarios.door_passing import DoorPassingScenario

PLANNERS = ["qcp", "vanilla-uct", "random-uct", "td-search"]
SMALL = dict(n_steps=2, n_simulations=4, rollout_length=2)


def test_every_name_of_the_issue_is_registered():
    assert set(PLANNERS + ["dqn", "ppo"]) <= set(algorithm_names())
    with pytest.raises(ValueError, match="unknown algorithm 'mcts'"):
        make_agent("mcts", "qcp/CoopNav-3-v0")


@pytest.mark.parametrize("env_id", list(qcp_envs.GAMES))
@pytest.mark.parametrize("name", PLANNERS)
def test_each_planner_learns_on_each_game_and_writes_the_shared_tags(tmp_path, name, env_id):
    agent = make_agent(name, gym.make(env_id), seed=0, tensorboard_log=str(tmp_path), **SMALL)
    agent.learn(4, tb_log_name=name)
    assert agent.iteration == 2 and len(agent.datasets[0]) > 0
    acc = EventAccumulator(str(next(tmp_path.glob(f"{name}_*"))))
    acc.Reload()
    assert set(TAGS.values()) | {REWARD_VS_EXPLORED_TAG} <= set(acc.Tags()["scalars"])
    agent.save(tmp_path / "agent")
    loaded = load_agent(name, tmp_path / "agent", env=gym.make(env_id))
    obs = np.stack([gym.make(env_id).reset(seed=s)[0] for s in range(5)])
    assert np.array_equal(loaded.predict(obs, deterministic=True)[0], agent.predict(obs, deterministic=True)[0])


def test_random_uct_expands_one_action_per_node_and_vanilla_all():
    from qcp_agents.uct import AllActions, OneRandomAction

    assert isinstance(make_agent("random-uct", "qcp/CoopNav-3-v0", **SMALL).rule, OneRandomAction)
    assert isinstance(make_agent("vanilla-uct", "qcp/CoopNav-3-v0", **SMALL).rule, AllActions)


def _robots_across(name: str, starts: np.ndarray, steps: int) -> int:
    """Robots on the far side of the wall after the planner acts ``steps`` times from each start."""
    game = DoorPassingScenario(slip_prob=0.0)
    agent = make_agent(name, gym.make("qcp/DoorPassing-v0", slip_prob=0.0), seed=0, n_simulations=16)
    rng = np.random.default_rng(0)
    across = 0
    for state in starts:
        for _ in range(steps):
            joint = np.array([agent._search.run(state, j, agent.policy, rng).root_action for j in range(2)])
            step = game.step_batch(state[None], joint[None], rng)
            state = step.states[0]
            if step.terminated[0]:
                break
        across += int(state[0] > game.width / 2) + int(state[4] < game.width / 2)
    return across


def test_td_search_stalls_at_the_wall():
    """The paper (Sec. IV-B, IV-D): greedily following the value estimate deadlocks at the wall.

    Measured here: TD-search never gets a robot through the door. Q-CP's optimistic search does
    not either at this budget (nor at 4x the simulations and 12-step roll-outs, 12 iterations of
    40 steps: docs/baselines.md): with starts and targets below the door, the door is more than a
    search horizon away against the distance gradient. The test records both.
    """
    starts = DoorPassingScenario().sample_initial_states(np.random.default_rng(7), 3)
    td = _robots_across("td-search", starts, steps=25)
    qcp = _robots_across("qcp", starts, steps=25)
    assert td == 0
    assert qcp >= td
