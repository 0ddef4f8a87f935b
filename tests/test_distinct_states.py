"""``distinct_states`` counts the states an algorithm made the simulator visit, the same way for a
planner (every state its searches' transitions produced, ``SearchResult.visited_keys``, and the
states it executed) and for a learner (its env's observations): on a game small enough to visit
whole, both count exactly the game's states."""

from __future__ import annotations

import importlib

import gymnasium as gym
import pytest

import baselines
from qcp_agents.compiled_search import CompiledUCTSearch

from test_third_party_game import FAST_ID, FAST_MODULE, GAME_ID, game, game_dir  # noqa: F401  (fixtures)
from helpers import forget

LENGTH = 4  # 4 x 4 cells: every (robot_0, robot_1) position pair, the 4 meetings (terminal) included
N_STATES = LENGTH * LENGTH


@pytest.fixture(scope="module")
def fast(game):  # noqa: F811
    forget([FAST_MODULE], [FAST_ID])
    yield importlib.import_module(FAST_MODULE)
    forget([FAST_MODULE], [FAST_ID])


@pytest.mark.parametrize("game_id, compiled", [(GAME_ID, False), (FAST_ID, True)], ids=["python", "compiled"])
def test_a_planner_counts_every_state_of_a_small_game(fast, game_id, compiled):
    agent = baselines.make_agent("vanilla-uct", gym.make(game_id, length=LENGTH), seed=0, policy_steps=5,
                                 n_simulations=16)
    assert isinstance(agent._search, CompiledUCTSearch)
    assert agent._search.compiles(agent.policy) == compiled
    agent.learn(20)
    history = [h["distinct_states"] for h in agent.history]
    assert history[-1] == N_STATES == len(agent.distinct)
    assert sum(h["new_distinct_states"] for h in agent.history) == N_STATES


def test_a_learner_counts_every_state_of_a_small_game(game):  # noqa: F811
    agent = baselines.make_agent("dqn", gym.make(GAME_ID, length=LENGTH), seed=0, learning_starts=10_000,
                                 buffer_size=500, batch_size=16, log_every=50)
    agent.learn(500)
    assert agent.history[-1]["distinct_states"] == N_STATES == len(agent.distinct)
    assert sum(h["new_distinct_states"] for h in agent.history) == N_STATES
