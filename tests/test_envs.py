"""Every game against PettingZoo's and Gymnasium's own test suites, SB3's env checker, and the
contracts of the shells (slip, determinism, bad input, batched model)."""

from __future__ import annotations

import importlib
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pettingzoo
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from pettingzoo.test import (api_test, max_cycles_test, parallel_api_test, parallel_seed_test, render_test, seed_test,
                             state_test)
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import qcp_envs
from qcp_envs.team_env import FlattenJointAction
from helpers import SUITE_GAME_IDS, game_module

GAME_IDS = SUITE_GAME_IDS  # the paper's games and CoopNav-8 (the other sizes: tests/test_coop_nav_sizes.py)
FEATURES = {"qcp/CoopNav-3-v0": 12, "qcp/YoubotHandover-v0": 5, "qcp/DoorPassing-v1": 8, "qcp/CoopNav-8-v0": 32}
ACTIONS = {"qcp/CoopNav-3-v0": 5, "qcp/YoubotHandover-v0": 10, "qcp/DoorPassing-v1": 5, "qcp/CoopNav-8-v0": 5}


@pytest.fixture(params=GAME_IDS)
def env_id(request):
    return request.param


def test_paper_dimensions(env_id):
    model = qcp_envs.make_model(env_id)
    assert model.n_features == FEATURES[env_id]
    assert model.n_actions == ACTIONS[env_id]
    assert model.slip_prob == 0.05
    env = gym.make(env_id)
    assert env.observation_space.shape == (FEATURES[env_id],)
    assert isinstance(env.action_space, gym.spaces.MultiDiscrete)
    assert list(env.action_space.nvec) == [ACTIONS[env_id]] * model.n_agents
    assert env.unwrapped.model.n_features == FEATURES[env_id]
    env.close()


def test_ids_registered_without_importing_the_games(env_id):
    """``import qcp_envs`` registers every id by name (no game module, numba or pybullet imported, so
    a CLI's ``--help`` is fast); the episode cap registered is the scenario's own."""
    code = ("import sys, gymnasium, pettingzoo, qcp_envs; "
            "print(sorted(m for m in sys.modules if m.startswith(('qcp_envs.scenarios', 'numba', 'pybullet')) "
            "or m in qcp_envs._GAME_MODULES or m.endswith(tuple(qcp_envs._GAME_MODULES))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
    model = qcp_envs.make_model(env_id)
    assert gym.spec(env_id).max_episode_steps == type(model).default_max_cycles
    assert pettingzoo.parallel_registry[env_id].max_cycles == type(model).default_max_cycles
    assert pettingzoo.aec_registry[env_id].max_cycles == type(model).default_max_cycles
    module = importlib.import_module(qcp_envs.GAMES[env_id])
    assert getattr(qcp_envs, module.__name__.rsplit(".", 1)[1]) is module


# ---------------------------------------------------------------- PettingZoo's own tests
def test_pettingzoo_parallel_api(env_id):
    parallel_api_test(game_module(env_id).parallel_env(), num_cycles=200)


def test_pettingzoo_aec_api(env_id):
    api_test(game_module(env_id).env(), num_cycles=200)


def test_pettingzoo_seed(env_id):
    parallel_seed_test(game_module(env_id).parallel_env, num_cycles=100)
    seed_test(game_module(env_id).env, num_cycles=100)


def test_pettingzoo_max_cycles(env_id):
    max_cycles_test(game_module(env_id))


def test_pettingzoo_render(env_id):
    render_test(game_module(env_id).env)


def test_pettingzoo_state(env_id):
    state_test(game_module(env_id).env(), game_module(env_id).parallel_env(), num_cycles=20)


def test_pettingzoo_registry(env_id):
    par = pettingzoo.make("parallel", env_id)
    obs, _ = par.reset(seed=0)
    assert set(obs) == set(par.possible_agents)
    aec = pettingzoo.make("aec", env_id)
    aec.reset(seed=0)
    assert aec.agent_selection == aec.possible_agents[0]
    par.close()
    aec.close()


# ---------------------------------------------------------------- Gymnasium and SB3 checkers
def test_gymnasium_check_env(env_id):
    env = gym.make(env_id)
    gym_check_env(env.unwrapped, skip_render_check=False)
    env.close()


def test_sb3_check_env(env_id):
    env = gym.make(env_id)
    sb3_check_env(env, warn=True)
    flat = FlattenJointAction(gym.make(env_id))
    sb3_check_env(flat, warn=True)
    env.close()
    flat.close()


def test_make_without_import():
    code = (
        "import gymnasium as gym, sys\n"
        "env = gym.make('qcp_envs:qcp/DoorPassing-v1')\n"
        "obs, _ = env.reset(seed=0)\n"
        "assert obs.shape == (8,), obs.shape\n"
        "assert 'qcp_envs' in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_constructor_kwargs_make_a_bigger_game():
    env = gym.make("qcp/CoopNav-3-v0", n_agents=4, grid_size=5)
    obs, _ = env.reset(seed=1)
    assert obs.shape == (16,)
    assert list(env.action_space.nvec) == [5, 5, 5, 5]
    assert obs.max() <= 4
    par = qcp_envs.coop_nav_3_v0.parallel_env(n_agents=4, grid_size=5, max_cycles=7)
    assert len(par.possible_agents) == 4 and par.max_cycles == 7
    with pytest.raises(ValueError, match="grid_size"):
        gym.make("qcp/CoopNav-3-v0", n_agents=20, grid_size=4)
    with pytest.raises(ValueError, match="slip_prob"):
        gym.make("qcp/DoorPassing-v1", slip_prob=1.5)


def test_flatten_joint_action_round_trip():
    env = FlattenJointAction(gym.make("qcp/CoopNav-3-v0"))
    assert env.action_space.n == 125
    for index in (0, 1, 7, 124):
        joint = env.action(index)
        assert env.joint_to_index(joint) == index
    assert list(env.action(1 * 25 + 2 * 5 + 3)) == [1, 2, 3]
    with pytest.raises(ValueError, match="125"):
        env.action(125)


# ---------------------------------------------------------------- stochastic outcomes
def test_slip_rate_matches_slip_prob(env_id):
    model = qcp_envs.make_model(env_id)
    rng = np.random.default_rng(0)
    batch = 4000
    states = model.sample_initial_states(rng, batch)
    actions = rng.integers(0, model.n_actions, size=(batch, model.n_agents))
    result = model.step_batch(states, actions, rng)
    n = result.slipped.size
    rate = result.slipped.mean()
    sigma = np.sqrt(0.05 * 0.95 / n)
    assert abs(rate - 0.05) < 4 * sigma, rate
    # unslipped agents execute what they chose; slipped ones a uniform draw (same action 1/A of the time)
    assert np.array_equal(result.executed[~result.slipped], actions[~result.slipped])
    changed = (result.executed != actions)[result.slipped].mean()
    assert abs(changed - (1 - 1 / model.n_actions)) < 0.05


def test_info_reports_slips_through_both_shells(env_id):
    env = gym.make(env_id, slip_prob=1.0)
    env.reset(seed=3)
    _, _, _, _, info = env.step(env.action_space.sample())
    assert info["slipped"].all()
    par = game_module(env_id).parallel_env(slip_prob=0.0)
    par.reset(seed=3)
    _, _, _, _, infos = par.step({a: 0 for a in par.agents})
    assert not any(i["slipped"] for i in infos.values())
    assert all(i["executed_action"] == 0 for i in infos.values())
    env.close()
    par.close()


# ---------------------------------------------------------------- determinism
def rollout(env, seed, steps=30):
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    trace = [obs]
    for _ in range(steps):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        trace.append(np.append(obs, reward))
        if terminated or truncated:
            break
    return trace


def test_same_seed_same_episode(env_id):
    a, b = gym.make(env_id), gym.make(env_id)
    ta, tb = rollout(a, 5), rollout(b, 5)
    assert len(ta) == len(tb) and all(np.array_equal(x, y) for x, y in zip(ta, tb))
    tc = rollout(a, 6)
    assert not all(np.array_equal(x, y) for x, y in zip(ta, tc))
    a.close()
    b.close()


def test_rewards_in_unit_interval(env_id):
    model = qcp_envs.make_model(env_id)
    rng = np.random.default_rng(1)
    states = model.sample_initial_states(rng, 256)
    for _ in range(20):
        result = model.step_batch(states, rng.integers(0, model.n_actions, (256, model.n_agents)), rng)
        assert np.all((result.rewards >= 0) & (result.rewards <= 1))
        assert result.states.shape == states.shape and result.terminated.dtype == bool
        states = result.states


# ---------------------------------------------------------------- the planning model
def test_batched_model_equals_single_steps(env_id):
    model = qcp_envs.make_model(env_id)
    rng = np.random.default_rng(2)
    states = model.sample_initial_states(rng, 64)
    for _ in range(5):
        actions = rng.integers(0, model.n_actions, size=(64, model.n_agents))
        before = states.copy()
        batch = model.dynamics(states, actions)
        assert np.array_equal(states, before), "dynamics must not modify its input"
        single = [model.dynamics(states[i : i + 1], actions[i : i + 1]) for i in range(64)]
        for k in range(3):
            assert np.allclose(batch[k], np.concatenate([s[k] for s in single]), atol=1e-9)
        states = batch[0]
    # step() is step_batch() on a batch of one: the same rng gives the same outcome
    state = model.initial_state(np.random.default_rng(0))
    joint = np.zeros(model.n_agents, dtype=np.int64)
    one = model.step(state, joint, np.random.default_rng(9))
    many = model.step_batch(state[None], joint[None], np.random.default_rng(9))
    assert np.array_equal(one.states, many.states) and np.array_equal(one.slipped, many.slipped)


def test_model_reachable_from_every_env_object(env_id):
    mod = game_module(env_id)
    assert gym.make(env_id).unwrapped.model.n_agents >= 2
    assert mod.parallel_env().model is not None
    assert mod.env().unwrapped.model is not None
    state = mod.parallel_env().model.initial_state(np.random.default_rng(0))
    assert state.ndim == 1


def test_state_keys_discretise_by_resolution(env_id):
    model = qcp_envs.make_model(env_id)
    states = model.sample_initial_states(np.random.default_rng(0), 10)
    keys = model.state_keys(states)
    assert keys.shape == (10, model.n_features) and keys.dtype == np.int64
    centres = keys * model.state_resolution
    noise = np.random.default_rng(1).uniform(-0.45, 0.45, size=centres.shape)
    assert np.array_equal(model.feature_keys(centres + noise * model.state_resolution), keys)
    assert not np.any(np.all(model.feature_keys(centres + 1.01 * model.state_resolution) == keys, axis=1))


# ---------------------------------------------------------------- bad input
BAD_ACTIONS = [
    (-1, "out of range"),
    (99, "out of range"),
    ("up", "type str"),
    (1.5, "not a whole number"),
    (float("nan"), "not a whole number"),
    (None, "type NoneType"),
    ([1], "type list"),
    (True, "type bool"),
]


@pytest.mark.parametrize("bad, message", BAD_ACTIONS)
def test_bad_parallel_action_is_rejected_and_changes_nothing(env_id, bad, message):
    env = game_module(env_id).parallel_env()
    twin = game_module(env_id).parallel_env()
    env.reset(seed=4)
    twin.reset(seed=4)
    actions = {a: 0 for a in env.agents}
    actions[env.agents[-1]] = bad
    with pytest.raises(ValueError, match=message) as err:
        env.step(actions)
    assert env.agents[-1] in str(err.value) and "expected" in str(err.value)
    # the rejected step changed nothing: the env goes on exactly like its twin
    good = {a: 1 for a in env.agents}
    out, twin_out = env.step(good), twin.step(good)
    assert all(np.array_equal(out[0][a], twin_out[0][a]) for a in env.agents)
    env.close()
    twin.close()


def test_unknown_and_missing_agents_are_named(env_id):
    env = game_module(env_id).parallel_env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown agent 'ghost'"):
        env.step({**{a: 0 for a in env.agents}, "ghost": 0})
    with pytest.raises(ValueError, match=f"no action for agent '{env.agents[-1]}'"):
        env.step({a: 0 for a in env.agents[:-1]})
    with pytest.raises(ValueError, match="unknown agent"):
        env.observation_space("ghost")
    env.close()


def test_bad_team_action_is_rejected(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    n = env.unwrapped.model.n_agents
    with pytest.raises(ValueError, match="one action per agent"):
        env.step([0] * (n + 1))
    with pytest.raises(ValueError, match="out of range"):
        env.step([0] * (n - 1) + [-3])
    with pytest.raises(ValueError, match="robot_0"):
        env.step([np.nan] + [0] * (n - 1))
    env.close()


def test_calls_out_of_order_get_clear_errors(env_id):
    par = game_module(env_id).parallel_env(max_cycles=1)
    with pytest.raises(RuntimeError, match="before reset"):
        par.step({a: 0 for a in par.possible_agents})
    par.reset(seed=0)
    par.step({a: 0 for a in par.agents})
    with pytest.raises(RuntimeError, match="episode ended"):
        par.step({a: 0 for a in par.possible_agents})
    team = gym.make(env_id, max_cycles=1).unwrapped
    with pytest.raises(RuntimeError, match="before reset"):
        team.step(team.action_space.sample())
    team.reset(seed=0)
    _, _, terminated, truncated, _ = team.step(team.action_space.sample())
    assert terminated or truncated
    with pytest.raises(RuntimeError, match="episode ended"):
        team.step(team.action_space.sample())
    with pytest.raises(ValueError, match="render_mode"):
        game_module(env_id).parallel_env(render_mode="pixels")
    par.close()
    team.close()


def test_rgb_render_is_a_picture(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) >= 4  # background, robots, targets, ...
    env.close()
