"""The SB3 learners of the factory (baselines/sb3.py): dqn, ppo and ppo-shared by name with their
tuned defaults, the same seed giving the same run, clear errors for bad overrides, and the names
users import from baselines.sb3. No mocks. (Their metrics: tests/test_callbacks.py; save, load and
resume: tests/test_bench_agent.py; their VecEnvs: tests/test_vec_envs.py.)"""

from __future__ import annotations

import gymnasium as gym
import pytest
import torch

import baselines
import qcp_envs  # noqa: F401  (registers the games)
from baselines import get_spec, make_agent
from baselines.sb3 import BenchDQN, BenchPPO, SharedPPO
from helpers import policy_params, tiny_learner

ALGOS = ["dqn", "ppo", "ppo-shared"]


@pytest.mark.parametrize("name", ALGOS)
def test_same_seed_same_run(name):
    def run(seed):
        agent = tiny_learner(name, "qcp/DoorPassing-v1", seed=seed)
        agent.learn(160)
        return agent

    a, b, c = run(1), run(1), run(2)
    assert [h["normalized_reward"] for h in a.history] == [h["normalized_reward"] for h in b.history]
    assert [h["distinct_states"] for h in a.history] == [h["distinct_states"] for h in b.history]
    assert all(torch.equal(x, y) for x, y in zip(policy_params(a), policy_params(b)))
    assert [h["normalized_reward"] for h in a.history] != [h["normalized_reward"] for h in c.history]


def test_factory_with_a_gym_id_and_registered_names():
    assert {"dqn", "ppo", "ppo-shared"} <= set(baselines.algorithm_names())
    agent = baselines.make_agent("dqn", "qcp/CoopNav-3-v0", seed=0)
    assert isinstance(agent, BenchDQN)
    assert agent.action_space == gym.spaces.Discrete(5**3)  # the flattened joint action
    assert agent.learning_rate == get_spec("dqn").defaults["learning_rate"]  # tuned, not SB3's default
    assert isinstance(make_agent("ppo", "qcp/DoorPassing-v1", seed=0, n_envs=1, batch_size=64), BenchPPO)
    shared = make_agent("ppo-shared", "qcp/DoorPassing-v1", seed=0, n_envs=1, batch_size=64)
    assert isinstance(shared, SharedPPO) and shared.env.num_envs == 2  # one row per robot
    assert make_agent("ppo", "qcp/CoopNav-3-v0", gamma=0.5, n_envs=1, batch_size=64).gamma == 0.5
    assert make_agent("dqn", "qcp/CoopNav-3-v0", gradient_steps=-1).gradient_steps == -1  # SB3's "as many as steps"


@pytest.mark.parametrize("overrides, match", [
    (dict(learning_rat=1e-3), "unknown hyperparameter 'learning_rat'.*learning_rate"),
    (dict(policy_kwargs=dict(net_arc=[8])), "unknown policy_kwargs entry 'net_arc'.*net_arch"),
    (dict(gamma=1.5), "gamma .* in \\[0, 1\\]"),
    (dict(learning_rate=-1), "learning_rate"),
    (dict(log_every=0), "log_every"),
    (dict(gradient_steps=0), "gradient_steps for 'dqn' must be an integer >= 1, got 0"),
    (dict(batch_size=True), "batch_size for 'dqn' must be an integer >= 1, got True"),
])
def test_bad_override_is_a_clear_error(overrides, match):
    with pytest.raises(ValueError, match=match):
        make_agent("dqn", "qcp/CoopNav-3-v0", **overrides)


def test_bad_override_of_ppo_shared_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown hyperparameter 'n_step'"):
        make_agent("ppo-shared", "qcp/CoopNav-3-v0", n_step=8)


def test_the_names_users_import_from_baselines_sb3_are_there():
    import baselines.sb3 as sb3
    from baselines.bench_agent import BenchAgentMixin, check_overrides
    from baselines.callbacks import DEFAULT_LOG_EVERY, BenchMetricsCallback
    from baselines.vec_envs import SB3VecEnv, find_game, make_shared_vec_env, make_team_vec_env

    assert sb3.SB3VecEnv is SB3VecEnv and sb3.find_game is find_game and sb3.BenchAgentMixin is BenchAgentMixin
    assert sb3.make_team_vec_env is make_team_vec_env and sb3.make_shared_vec_env is make_shared_vec_env
    assert sb3.BenchMetricsCallback is BenchMetricsCallback and sb3.DEFAULT_LOG_EVERY == DEFAULT_LOG_EVERY == 500
    assert sb3.check_overrides is check_overrides  # moved beside BenchAgentMixin, which uses it too
    assert all(hasattr(sb3, name) for name in sb3.__all__)
