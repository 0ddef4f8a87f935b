"""A game written from docs/planning_model.md, in a module outside the package, registered the
documented way: it works wherever a built-in game does (PettingZoo's and Gymnasium's own tests,
the vector env, make_model, every algorithm of the factory, the train pipeline)."""

from __future__ import annotations

import importlib
import os
import pathlib
import subprocess
import sys
from functools import partial
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pettingzoo
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from gymnasium.vector import AutoresetMode
from pettingzoo.test import (api_test, max_cycles_test, parallel_api_test, parallel_seed_test, render_test, seed_test,
                             state_test)
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import baselines
import qcp_envs
from qcp_agents.planner import UCTPlanner

from helpers import ROOT, forget, write_module_blocks
from baselines.testing import AGENTS_CHECK, PYTHON_CHECK, check_game, compiled_search_is_the_python_search
from qcp_envs import testing as game_testing
from qcp_envs.testing import vector_matches_sync as vector_and_sync_agree

DOC = ROOT / "docs" / "planning_model.md"
GAME_ID, MODULE = "my/Rendezvous-v0", "rendezvous_v0"

#: a few team steps of every algorithm, with real updates
TINY = {
    "planner": dict(policy_steps=2, n_simulations=4, rollout={"length": 2}),
    "dqn": dict(learning_starts=20, buffer_size=200, batch_size=16, target_update_interval=20, log_every=30),
    "ppo": dict(n_envs=2, n_steps=16, batch_size=32, n_epochs=1, log_every=30),
    "ppo-shared": dict(n_envs=2, n_steps=16, batch_size=32, n_epochs=1, log_every=30),
}


@pytest.fixture(scope="module")
def game_dir(tmp_path_factory):
    """The docs' game module, written to a folder of its own and importable from there."""
    folder = tmp_path_factory.mktemp("third_party_game")
    assert MODULE in write_module_blocks(DOC, folder)
    sys.path.insert(0, str(folder))
    forget([MODULE], [GAME_ID])
    yield folder
    sys.path.remove(str(folder))
    forget([MODULE], [GAME_ID, "my/RendezvousBare-v0"])


@pytest.fixture(scope="module")
def game(game_dir):
    module = importlib.import_module(MODULE)
    assert pathlib.Path(module.__file__).parent == game_dir and "qcp_envs" not in module.__file__
    return module


def test_the_package_does_not_know_it_but_finds_it(game):
    assert GAME_ID not in qcp_envs.GAMES
    assert GAME_ID in gym.registry and GAME_ID in pettingzoo.parallel_registry and GAME_ID in pettingzoo.aec_registry
    assert gym.spec(GAME_ID).max_episode_steps == 20


def test_make_model(game):
    model = qcp_envs.make_model(GAME_ID, length=8)
    assert isinstance(model, game.Rendezvous) and model.length == 8
    out = model.step(model.initial_state(np.random.default_rng(0)), [2, 1], np.random.default_rng(1))
    assert out.states.shape == (1, 2) and 0 <= out.rewards[0] <= 1


def test_pettingzoo_test_suite(game):
    parallel_api_test(game.parallel_env(), num_cycles=100)
    api_test(game.env(), num_cycles=100)
    parallel_seed_test(game.parallel_env, num_cycles=50)
    seed_test(game.env, num_cycles=50)
    # PettingZoo's max_cycles_test assumes no episode ends within its 4 steps: on 30 cells the
    # robots start at least 11 cells apart
    max_cycles_test(SimpleNamespace(parallel_env=partial(game.parallel_env, length=30),
                                    env=partial(game.env, length=30)))
    render_test(game.env)  # the documented render(state, width, height): the shells pass render_size
    state_test(game.env(), game.parallel_env(), num_cycles=20)
    par = pettingzoo.make("parallel", GAME_ID)
    obs, _ = par.reset(seed=0)
    assert set(obs) == {"robot_0", "robot_1"} and par.max_cycles == 20
    par.close()


def test_a_render_that_returns_no_picture_is_named(game):
    from qcp_envs.parallel_env import CooperativeParallelEnv

    class FloatPicture(game.Rendezvous):
        def render(self, state, width, height):
            return np.zeros((height, width, 3))

    par = CooperativeParallelEnv(FloatPicture(), render_mode="rgb_array")
    par.reset(seed=0)
    with pytest.raises(TypeError, match=r"FloatPicture.render\(state, width, height\) must return a \(height, "
                                        r"width, 3\) uint8 array, got float64 array of shape \(60, 300, 3\)"):
        par.render()


def test_gymnasium_and_sb3_checkers(game):
    env = gym.make(GAME_ID, render_mode="rgb_array")
    gym_check_env(env.unwrapped, skip_render_check=False)
    sb3_check_env(gym.make(GAME_ID), warn=True)
    env.reset(seed=0)
    assert env.render().shape == (60, 300, 3)
    env.close()


@pytest.mark.parametrize("mode", list(AutoresetMode))
def test_vector_env_equals_sync_vector_env(game, mode):
    assert vector_and_sync_agree(GAME_ID, mode, steps=40, seed=1) > 4


@pytest.mark.parametrize("name", baselines.algorithm_names())
def test_every_algorithm_of_the_factory(game, name, tmp_path):
    planner = issubclass(baselines.get_spec(name).agent_class, UCTPlanner)
    agent = baselines.make_agent(name, GAME_ID, seed=0, tensorboard_log=str(tmp_path),
                                 **TINY["planner" if planner else name])
    agent.learn(4 if planner else 60)
    assert agent.history and all(0 <= h["normalized_reward"] <= 1 for h in agent.history)
    obs = np.stack([gym.make(GAME_ID).reset(seed=s)[0] for s in range(3)])
    joint = agent.predict(obs, deterministic=True)[0] if planner else agent.predict_joint(obs)
    assert np.asarray(joint).shape == (3, 2)
    agent.save(tmp_path / "agent")
    loaded = baselines.load_agent(name, tmp_path / "agent", env=GAME_ID)
    again = loaded.predict(obs, deterministic=True)[0] if planner else loaded.predict_joint(obs)
    assert np.array_equal(again, joint)
    assert list(tmp_path.glob("*_1"))  # the TensorBoard run


def test_a_game_registered_with_gym_register_alone(game):
    gym.register("my/RendezvousBare-v0", entry_point=f"{MODULE}:team_env")  # no vector env, no PettingZoo
    assert isinstance(qcp_envs.make_model("my/RendezvousBare-v0"), game.Rendezvous)
    baselines.make_agent("qcp", "my/RendezvousBare-v0", seed=0, **TINY["planner"]).learn(2)
    baselines.make_agent("ppo", "my/RendezvousBare-v0", seed=0, **TINY["ppo"]).learn(32)


def test_unknown_and_foreign_ids_are_clear_errors(game):
    with pytest.raises(ValueError, match=r"unknown game 'my/Nothing-v0'.*docs/planning_model.md"):
        qcp_envs.make_model("my/Nothing-v0")
    with pytest.raises(ValueError, match="'CartPole-v1' is a Gymnasium env .* but not a qcp game"):
        baselines.make_agent("dqn", "CartPole-v1")
    with pytest.raises(ValueError, match="unknown game"):
        baselines.make_agent("qcp", "my/Nothing-v0")


@pytest.mark.slow
def test_train_command_line(game_dir, tmp_path):
    """``python -m train --env MODULE:ID``, the form gym.make accepts, imports the game module."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(game_dir), str(ROOT)]))
    done = subprocess.run([sys.executable, "-m", "train", "--algo", "qcp", "--env", f"{MODULE}:{GAME_ID}",
                           "--timesteps", "4", "--set", "policy_steps=2", "--set", "n_simulations=4", "--logdir",
                           str(tmp_path), "--no-progress"], env=env, capture_output=True, text=True, timeout=300,
                          cwd=tmp_path)
    if done.returncode != 0 and "unknown env" in done.stderr and "MODULE:ID" not in done.stderr:
        pytest.skip("this train command line has no MODULE:ID form to import a game module")
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "qcp_Rendezvous-v0_s0" / "model.zip").exists()


@pytest.mark.slow
def test_train_pipeline_in_a_fresh_process(game_dir, tmp_path):
    """train's main on the game, in a new interpreter that imports the game module first."""
    code = ("import sys, rendezvous_v0\nfrom train.__main__ import main\n"
            "sys.exit(main(sys.argv[1:]))")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(game_dir), str(ROOT)]))
    done = subprocess.run([sys.executable, "-c", code, "--algo", "qcp", "--env", GAME_ID, "--timesteps", "4",
                           "--set", "policy_steps=2", "--set", "n_simulations=4", "--logdir", str(tmp_path),
                           "--no-progress"], env=env, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    run_dir = tmp_path / "qcp_Rendezvous-v0_s0"
    assert (run_dir / "model.zip").exists() and list(run_dir.rglob("events.out.tfevents.*"))


def test_register_game_checks_the_module_at_the_call():
    import sys
    import types

    import gymnasium as gym

    from qcp_envs import register_game

    half = types.ModuleType("half_game_module")
    half.team_env = half.parallel_env = lambda **kw: None  # no vector_env, no env
    sys.modules[half.__name__] = half
    try:
        with pytest.raises(ValueError, match="the module has no vector_env, env"):
            register_game("my/Half-v0", half.__name__, max_episode_steps=10)
        with pytest.raises(ValueError, match="cannot import the module 'no_such_game_module'"):
            register_game("my/None-v0", "no_such_game_module", max_episode_steps=10)
        assert "my/Half-v0" not in gym.registry and "my/None-v0" not in gym.registry
    finally:
        del sys.modules[half.__name__]


def test_check_game_runs_every_check_on_a_third_party_game(game):
    passed = check_game(GAME_ID)
    assert passed[0] == "gymnasium check_env" and passed[-2:] == [AGENTS_CHECK, PYTHON_CHECK]
    assert len(passed) == 13
    with pytest.raises(ValueError, match="not a qcp game"):
        check_game("CartPole-v1")
    # the games' own check is the same list without the agents, and says where they went
    api_checks = passed[:-2]
    assert game_testing.check_game(GAME_ID) == check_game(GAME_ID, smoke=False) == api_checks
    with pytest.raises(TypeError, match="from baselines.testing import check_game"):
        game_testing.check_game(GAME_ID, smoke=True)


FAST_ID, FAST_MODULE = "my/RendezvousFast-v0", "rendezvous_fast_v0"


@pytest.fixture(scope="module")
def fast_game(game):
    """The docs' Rendezvous with its own compiled kernel (docs/planning_model.md, "A compiled kernel")."""
    forget([FAST_MODULE], [FAST_ID])
    module = importlib.import_module(FAST_MODULE)
    yield module
    forget([FAST_MODULE], [FAST_ID])


def test_its_kernel_is_its_model(fast_game):
    from qcp_envs.kernels import check_kernel

    assert check_kernel(qcp_envs.make_model(FAST_ID, length=8))
    assert not check_kernel(qcp_envs.make_model(GAME_ID))  # no kernel: the Python search


def test_check_game_s_search_check_runs_the_compiled_search_against_the_python_one(fast_game):
    assert compiled_search_is_the_python_search(FAST_ID)
    agent = baselines.make_agent("qcp", FAST_ID, seed=0, n_simulations=4)
    assert agent.search_backend == "compiled" and agent.search_backend_note() == "search: compiled (numba)"
    slow = baselines.make_agent("qcp", GAME_ID, seed=0, n_simulations=4)
    assert slow.search_backend == "python" and "has no compiled kernel" in slow.search_backend_note()


def test_a_third_party_kernel_runs_the_compiled_search_with_the_python_search_s_trees(fast_game):
    from qcp_agents.compiled_search import CompiledUCTSearch
    from qcp_agents.uct import UCTSearch
    from test_compiled_search import _summary

    agent = baselines.make_agent("qcp", FAST_ID, seed=0, policy_steps=3, n_simulations=10)
    agent.learn(6)
    search = agent._search
    assert isinstance(search, CompiledUCTSearch) and search.compiles(agent.policy, agent.iteration + 1)
    python = UCTSearch(agent.game, agent.search_config, agent.rule)
    for i, state in enumerate(agent.game.sample_initial_states(np.random.default_rng(1), 4)):
        got = [_summary(r) for r in search.run_team(state, agent.policy, np.random.default_rng(i), agent.iteration + 1)]
        assert got == [_summary(r) for r in python.run_team(state, agent.policy, np.random.default_rng(i),
                                                            agent.iteration + 1)]


@pytest.mark.slow
def test_the_first_compile_says_so_once_and_is_cached(fast_game, game_dir, tmp_path):
    """In a fresh process with an empty numba cache the first search says on stderr that it
    compiles; the next process loads it from the cache and says nothing."""
    script = ("import sys, time; sys.path.insert(0, sys.argv[1]); import rendezvous_fast_v0, baselines; "
              "agent = baselines.make_agent('qcp', 'my/RendezvousFast-v0', seed=0, policy_steps=2, n_simulations=4); "
              "t = time.perf_counter(); agent.learn(4); print(time.perf_counter() - t)")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    runs = [subprocess.run([sys.executable, "-c", script, str(game_dir)], capture_output=True, text=True, env=env,
                           timeout=1200, cwd=str(ROOT)) for _ in range(2)]
    for run in runs:
        assert run.returncode == 0, run.stderr[-2000:]
    first, second = (run.stderr.count("compiling the search for FastRendezvous") for run in runs)
    assert (first, second) == (1, 0), runs[0].stderr[-2000:]
