"""CoopNav with 2 to 8 robots (qcp_envs/coop_nav_v0.py): the grid rule, the registered ids and
their keywords, every size through the package's own game checks, one compile for every size, the
8th colour, and the parameter-shared PPO at N = 8."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pettingzoo
import pytest

import qcp_envs
from qcp_envs import coop_nav_v0
from qcp_envs.registration import BUILTIN_GAME_KWARGS, BUILTIN_GAMES

SIZES = list(coop_nav_v0.TEAM_SIZES)
IDS = {n: f"qcp/CoopNav-{n}-v0" for n in SIZES}
#: game_fingerprint("qcp/CoopNav-3-v0") at 5e5be50, before the team sizes: the record's game is unchanged
COOPNAV3_FINGERPRINT = "9bdb9c4bb264"


def test_the_grid_rule():
    assert [coop_nav_v0.grid_for(n) for n in SIZES] == [4, 4, 5, 6, 6, 7, 7]
    for n in range(1, 17):
        g = coop_nav_v0.grid_for(n)
        assert n / g**2 <= coop_nav_v0.MAX_DENSITY  # never more crowded than CoopNav-3
        assert g == 2 or n / (g - 1) ** 2 > coop_nav_v0.MAX_DENSITY  # and the smallest grid that is not
        assert g == math.ceil(math.sqrt(16 * n / 3))
    assert coop_nav_v0.grid_for(3) == 4  # the paper's grid
    for bad in (0, 17, 2.5, "3"):
        with pytest.raises(ValueError):
            coop_nav_v0.grid_for(bad)


@pytest.mark.parametrize("n", SIZES)
def test_each_size_is_registered_with_its_keywords(n):
    env_id = IDS[n]
    assert env_id in qcp_envs.GAMES and env_id in gym.registry
    assert env_id in pettingzoo.parallel_registry and env_id in pettingzoo.aec_registry
    if n == 3:  # the paper's game keeps its own module and id
        assert BUILTIN_GAMES[env_id] == "qcp_envs.coop_nav_3_v0" and env_id not in BUILTIN_GAME_KWARGS
    else:
        kwargs = {"n_agents": n, "grid_size": coop_nav_v0.grid_for(n)}
        assert BUILTIN_GAMES[env_id] == "qcp_envs.coop_nav_v0"
        assert BUILTIN_GAME_KWARGS[env_id] == kwargs  # written out in registration.py: agrees with the rule
        assert gym.spec(env_id).kwargs == kwargs
        assert pettingzoo.parallel_registry[env_id].kwargs == kwargs == pettingzoo.aec_registry[env_id].kwargs
    env = gym.make(env_id)
    model = env.unwrapped.model
    assert (model.n_agents, model.grid_size) == (n, coop_nav_v0.grid_for(n))
    assert env.observation_space.shape == (4 * n,) and list(env.action_space.nvec) == [5] * n
    assert gym.spec(env_id).max_episode_steps == 50
    env.close()
    par = pettingzoo.make("parallel", env_id)
    assert len(par.possible_agents) == n
    obs, _ = par.reset(seed=0)
    assert all(o.shape == (5 * n,) for o in obs.values())  # team features + one-hot
    par.close()
    vec = gym.make_vec(env_id, num_envs=3, vectorization_mode="vector_entry_point")
    assert vec.reset(seed=0)[0].shape == (3, 4 * n)
    vec.close()


def test_the_module_takes_the_team_size():
    assert coop_nav_v0.parallel_env(n_agents=5).model.grid_size == 6
    assert len(coop_nav_v0.parallel_env(n_agents=5).possible_agents) == 5
    assert coop_nav_v0.team_env(n_agents=6, grid_size=8).model.grid_size == 8  # an explicit grid wins
    assert coop_nav_v0.vector_env(2, n_agents=7).reset(seed=0)[0].shape == (2, 28)
    env = gym.make("qcp/CoopNav-8-v0", slip_prob=0.0)  # a caller's keywords join the id's
    assert env.unwrapped.model.n_agents == 8 and env.unwrapped.model.slip_prob == 0.0
    with pytest.raises(ValueError, match="too few"):
        coop_nav_v0.parallel_env(n_agents=8, grid_size=2)


def test_coopnav3_is_the_record_game():
    from eval.runs import game_fingerprint

    assert game_fingerprint("qcp/CoopNav-3-v0") == COOPNAV3_FINGERPRINT


def test_one_compile_serves_every_size():
    numba = pytest.importorskip("numba")
    types = {str(numba.typeof(coop_nav_v0.coop_nav(n).compiled_kernel().params)) for n in SIZES}
    assert len(types) == 1


def test_eight_robots_have_eight_colours():
    from qcp_envs.rendering import AGENT_COLOURS, agent_colour

    assert len({tuple(agent_colour(i)) for i in range(8)}) == 8
    assert AGENT_COLOURS[:7].tolist()[0] == [220, 50, 47]  # the first seven kept theirs
    env = gym.make("qcp/CoopNav-8-v0", render_mode="rgb_array")
    env.reset(seed=3)
    frame = np.asarray(env.render())
    seen = {tuple(c) for c in frame.reshape(-1, 3)}
    assert all(tuple(agent_colour(i)) in seen for i in range(8))
    env.close()


@pytest.mark.parametrize("n", [2, 8])
def test_check_game_with_agents(n):
    from baselines.testing import COMPILED_CHECK, check_game

    assert check_game(IDS[n])[-1] == COMPILED_CHECK


@pytest.mark.slow
@pytest.mark.parametrize("n", [4, 5, 6, 7])
def test_check_game_with_agents_slow(n):
    from baselines.testing import COMPILED_CHECK, check_game

    assert check_game(IDS[n])[-1] == COMPILED_CHECK


def test_parameter_shared_ppo_at_eight_robots():
    from baselines import make_agent

    agent = make_agent("ppo-shared", gym.make("qcp/CoopNav-8-v0"), seed=0, n_steps=8, batch_size=16, n_envs=1)
    assert agent.observation_space.shape == (40,) and agent.action_space.n == 5  # 5N inputs, one robot's moves
    agent.learn(64)
    obs, _ = gym.make("qcp/CoopNav-8-v0").reset(seed=0)
    assert agent.predict_joint(obs).shape == (8,)
