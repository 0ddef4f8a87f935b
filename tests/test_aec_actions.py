"""The PettingZoo AEC env checks each agent's action as that agent steps (issue 38): ``step(nan)`` or
any invalid action is a ValueError naming the agent and the allowed actions, keeps nothing, and
never poisons the next agent's valid step (the plain parallel_to_aec wrapper kept the NaN and
blamed every later step on it until reset())."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pettingzoo.test import api_test

from qcp_envs import coop_nav_3_v0 as coopnav
from qcp_envs import door_passing_v1 as door

BAD = [math.nan, math.inf, -1, 99, 1.5, "1", None, True, np.array([1, 2]), [0]]


@pytest.mark.parametrize("make", [coopnav.env, coopnav.raw_env], ids=["env", "raw_env"])
@pytest.mark.parametrize("bad", BAD, ids=[repr(b) if not isinstance(b, np.ndarray) else "array" for b in BAD])
@pytest.mark.parametrize("turn", [0, 1, 2], ids=["first agent", "middle agent", "last agent"])
def test_an_invalid_action_names_its_agent_and_keeps_nothing(make, bad, turn):
    env, reference = make(), make()
    for e in (env, reference):
        e.reset(seed=3)
    allowed = f"[0, {env.unwrapped.model.n_actions - 1}]"
    for agent in env.agents[:turn]:  # the agents before it give valid actions
        env.step(1)
        reference.step(1)
    agent = env.agent_selection
    with pytest.raises(ValueError) as info:
        env.step(bad)
    message = str(info.value)
    assert repr(agent) in message and allowed in message and "\n" not in message
    assert env.agent_selection == agent  # still its turn: the bad action was not taken
    for _ in range(len(env.possible_agents) - turn):  # it and the agents after it, valid: the joint
        env.step(2)  # step happens as if the bad action never was
        reference.step(2)
    for a in env.possible_agents:
        assert np.array_equal(env.observe(a), reference.observe(a)) and env.rewards[a] == reference.rewards[a]


def test_a_valid_step_after_a_refused_one_of_the_previous_agent_is_taken():
    env = door.env()
    env.reset(seed=0)
    first, second = env.agents[:2]
    with pytest.raises(ValueError, match=rf"agent {first!r}"):
        env.step(math.nan)
    env.step(0)  # the first agent, now valid
    assert env.agent_selection == second
    env.step(0)  # the second agent's valid step is not blamed on the first agent's NaN
    env.step(np.int64(1))
    env.step(np.float64(2.0))  # a whole float is an action (as the parallel env takes it)


@pytest.mark.parametrize("make", [coopnav.env, door.env], ids=["coopnav", "door"])
def test_the_checked_aec_env_passes_pettingzoos_api_test(make):
    api_test(make(), num_cycles=20)
