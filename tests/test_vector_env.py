"""The Gymnasium side of every game: registered episode lengths and the batched vector env against
Gymnasium's SyncVectorEnv step for step. (SB3 on it, through ``baselines.vec_envs.SB3VecEnv``:
tests/test_vec_envs.py.)"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

import qcp_envs
from helpers import SHORT_COOPNAV, SUITE_GAME_IDS, make_vec
from qcp_envs.vector_env import TeamVectorEnv

from qcp_envs.testing import vector_matches_sync as vector_and_sync_agree

GAME_IDS = SUITE_GAME_IDS  # the paper's games and CoopNav-8


@pytest.fixture(params=GAME_IDS)
def env_id(request):
    return request.param


def test_every_id_has_its_episode_length(env_id):
    spec = gym.spec(env_id)
    model = qcp_envs.make_model(env_id)
    assert spec.max_episode_steps == model.max_cycles == type(model).default_max_cycles
    assert spec.vector_entry_point is not None
    env = gym.make(env_id)
    env.reset(seed=0)
    steps, truncated, terminated = 0, False, False
    while not (truncated or terminated):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps += 1
    assert terminated or steps == spec.max_episode_steps  # the shell and the TimeLimit agree
    env.close()


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_env_equals_sync_vector_env_step_for_step(env_id, mode):
    vector_and_sync_agree(env_id, mode, steps=30, seed=3, max_cycles=7)


@pytest.mark.parametrize("mode", list(AutoresetMode))
def test_every_autoreset_mode_with_successes_and_both_limits(mode):
    assert vector_and_sync_agree("qcp/CoopNav-3-v0", mode, steps=60, seed=11, **SHORT_COOPNAV) > 20
    # the TimeLimit below the game's own limit: max_episode_steps truncates, as gym.make's TimeLimit does
    vector_and_sync_agree("qcp/CoopNav-3-v0", mode, steps=40, seed=12, n_agents=1, grid_size=3, max_episode_steps=4)


def test_default_make_vec_is_the_batched_env_and_seeds_like_sync():
    envs = gym.make_vec("qcp/DoorPassing-v1", num_envs=3)  # the vector entry point is the default
    assert isinstance(envs.unwrapped, TeamVectorEnv) and envs.unwrapped.max_episode_steps == 40
    first, _ = envs.reset(seed=[4, 5, 6])
    again, _ = envs.reset(seed=4)
    assert np.array_equal(first, again)
    assert envs.observation_space.shape == (3, 8) and envs.action_space.shape == (3, 2)
    assert envs.unwrapped.states.shape == (3, 8)
    envs.close()


def test_vector_env_rejects_bad_input_clearly():
    envs = make_vec("qcp/DoorPassing-v1", AutoresetMode.NEXT_STEP, num_envs=2)
    with pytest.raises(RuntimeError, match="before reset"):
        envs.step(np.zeros((2, 2), dtype=np.int64))
    envs.reset(seed=0)
    with pytest.raises(ValueError, match=r"num_envs=2, n_agents=2"):
        envs.step(np.zeros((3, 2), dtype=np.int64))
    with pytest.raises(ValueError, match="env 1: action 7 of agent 'robot_1' is out of range"):
        envs.step(np.array([[0, 0], [0, 7]]))
    with pytest.raises(ValueError, match="autoreset_mode must be one of"):
        make_vec("qcp/DoorPassing-v1", "sometimes")
    with pytest.raises(ValueError, match="num_envs"):
        make_vec("qcp/DoorPassing-v1", AutoresetMode.NEXT_STEP, num_envs=0)
    envs.close()


def test_vector_env_renders_one_frame_per_env():
    envs = make_vec("qcp/DoorPassing-v1", AutoresetMode.NEXT_STEP, num_envs=2, render_mode="rgb_array")
    envs.reset(seed=0)
    frames = envs.render()
    assert len(frames) == 2 and frames[0].shape == (240, 560, 3) and frames[0].dtype == np.uint8
    envs.close()
