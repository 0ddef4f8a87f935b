"""The metrics callback of the SB3 learners (baselines/callbacks.py): real (tiny) training of each
learner on both games, the history's windows and the shared TensorBoard tags read back from the
event files. No mocks."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import qcp_envs  # noqa: F401  (registers the games)
from helpers import policy_params, tiny_learner
from qcp_envs.metrics import PLANNER_KEYS, REWARD_CURVES, SHARED_KEYS, TAGS, curve_step

GAMES = ["qcp/CoopNav-3-v0", "qcp/DoorPassing-v1"]
ALGOS = ["dqn", "ppo", "ppo-shared"]
STEPS = 256


def scalars(folder):
    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {tag: acc.Scalars(tag) for tag in acc.Tags()["scalars"]}


@pytest.mark.parametrize("game", GAMES)
@pytest.mark.parametrize("name", ALGOS)
def test_learns_and_writes_the_shared_tags(tmp_path, name, game):
    env = gym.make(game)
    agent = tiny_learner(name, env, tensorboard_log=str(tmp_path))
    before = policy_params(agent)
    agent.learn(STEPS, tb_log_name="run")
    assert any(not torch.equal(a, b) for a, b in zip(before, policy_params(agent))), "no gradient step was taken"
    assert agent.num_timesteps >= STEPS * agent.rows_per_team_step

    hist = agent.history
    assert len(hist) >= 2 and all(set(h) == set(SHARED_KEYS) for h in hist)  # a learner expands nothing
    assert [h["iteration"] for h in hist] == list(range(1, len(hist) + 1))
    assert all(0.0 <= h["normalized_reward"] <= 1.0 for h in hist)
    steps = [h["simulator_transitions"] for h in hist]
    assert steps == sorted(steps) and steps[-1] == hist[-1]["timesteps"] >= STEPS
    assert hist[-1]["distinct_states"] == len(agent.distinct) == sum(h["new_distinct_states"] for h in hist)
    assert 0 < hist[-1]["distinct_states"] <= steps[-1] + 2 * agent.bench_n_envs + 1
    cpu = [h["cpu_seconds"] for h in hist]
    assert cpu == sorted(cpu) and cpu[0] > 0 and cpu[-1] == agent.cpu_seconds

    events = scalars(tmp_path / "run_1")
    for metric, tag in TAGS.items():
        if metric in PLANNER_KEYS:
            assert tag not in events, f"a learner wrote the planners' {tag}"
            continue
        assert tag in events, f"{tag} missing; got {sorted(events)}"
        assert [e.step for e in events[tag]] == [h["timesteps"] for h in hist]
        np.testing.assert_allclose([e.value for e in events[tag]], [h[metric] for h in hist], rtol=1e-5)
    assert REWARD_CURVES["expanded_states"] not in events
    for metric in ("simulator_transitions", "cpu_seconds"):
        curve = events[REWARD_CURVES[metric]]
        assert [e.step for e in curve] == [curve_step(metric, h[metric]) for h in hist]
        np.testing.assert_allclose([e.value for e in curve], [h["normalized_reward"] for h in hist], rtol=1e-5)

    obs, _ = env.reset(seed=3)
    joint = agent.predict_joint(obs)
    assert joint.shape == (env.unwrapped.model.n_agents,) and env.action_space.contains(joint)
    env.step(joint)
