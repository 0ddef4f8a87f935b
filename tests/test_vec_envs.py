"""The VecEnvs of the SB3 learners (baselines/vec_envs.py): the game found under every stack,
success made absorbing with the agent's own discount, clear errors for a bad env, and a game's
batched vector env through the SB3 adapter (equal to SB3's DummyVecEnv, and PPO trains on it)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

import qcp_envs  # noqa: F401  (registers the games)
from baselines import make_agent
from baselines.vec_envs import SB3VecEnv, find_game, make_shared_vec_env, make_team_vec_env
from helpers import SHORT_COOPNAV, make_vec, tiny_learner
from qcp_envs.parallel_env import CooperativeParallelEnv


def test_find_game_under_every_stack_the_learners_use():
    team = gym.make("qcp/DoorPassing-v1")
    model = team.unwrapped.model
    assert find_game(team) is model
    assert find_game(CooperativeParallelEnv(model)) is model
    flat = make_team_vec_env(team, n_envs=2, flatten=True)  # Monitor, FlattenJointAction, DummyVecEnv, absorbing
    assert find_game(flat) is model and flat.action_space == gym.spaces.Discrete(25)
    shared = make_shared_vec_env(team, n_envs=2)  # SuperSuit copies the parallel env built on the model
    assert type(find_game(shared)) is type(model) and shared.num_envs == 2 * model.n_agents
    assert find_game(gym.make("CartPole-v1")) is None and find_game(None) is None


def test_absorbing_success_matches_the_planners_terminal_value():
    agent = tiny_learner("dqn", "qcp/CoopNav-3-v0")
    wrapper = agent.env
    assert wrapper.enabled and wrapper.gamma == agent.gamma
    assert not tiny_learner("dqn", "qcp/CoopNav-3-v0", absorbing_success=False).env.enabled


def test_bad_env_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown game"):
        make_agent("ppo", "qcp/NoSuchGame-v0")
    with pytest.raises(ValueError, match="team env"):
        make_agent("ppo-shared", gym.make("CartPole-v1"))


# ---------------------------------------------------------------- a game's vector env through the adapter
def test_sb3_adapter_equals_dummy_vec_env():
    ours = SB3VecEnv(make_vec("qcp/CoopNav-3-v0", AutoresetMode.SAME_STEP, **SHORT_COOPNAV))
    dummy = DummyVecEnv([lambda: gym.make("qcp/CoopNav-3-v0", **SHORT_COOPNAV) for _ in range(4)])
    ours.seed(5)
    dummy.seed(5)
    assert np.array_equal(ours.reset(), dummy.reset())
    rng = np.random.default_rng(1)
    ends = 0
    for t in range(40):
        actions = rng.integers(0, 5, size=(4, 1))
        a, b = ours.step(actions), dummy.step(actions)
        for x, y in zip(a[:3], b[:3]):
            assert x.dtype == y.dtype and np.array_equal(x, y), t
        for info_a, info_b in zip(a[3], b[3]):
            assert info_a.keys() == info_b.keys()
            assert all(np.array_equal(info_a[k], info_b[k]) for k in info_a)
        ends += int(a[2].sum())
    assert ends > 20
    with pytest.raises(ValueError, match="SAME_STEP"):
        SB3VecEnv(make_vec("qcp/CoopNav-3-v0", AutoresetMode.NEXT_STEP))


def test_sb3_ppo_trains_on_the_batched_vector_env():
    venv = VecMonitor(SB3VecEnv(make_vec("qcp/DoorPassing-v1", AutoresetMode.SAME_STEP, num_envs=8, max_cycles=20)))
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=2, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(512)
    assert model.num_timesteps == 512
    assert len(model.ep_info_buffer) >= 8  # 8 envs x 64 steps, 20-step episodes: the Monitor saw them end
    assert all(0 <= e["r"] <= 20 for e in model.ep_info_buffer)
    assert any(not np.array_equal(b, p.detach()) for b, p in zip(before, model.policy.parameters()))
    actions, _ = model.predict(venv.reset(), deterministic=True)
    assert actions.shape == (8, 2)
    venv.close()
