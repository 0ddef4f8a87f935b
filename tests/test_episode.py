"""The episode bookkeeping the env shells share (qcp_envs.episode): a step before a reset or after
the end is refused, success terminates, the game's limit truncates, and a shell's limit may be lowered."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import qcp_envs
from qcp_envs import coop_nav_3_v0
from qcp_envs.episode import Episode, truncated


def test_the_limit_truncates_only_what_did_not_succeed():
    assert truncated(np.array([4, 5, 5]), np.array([False, False, True]), 5).tolist() == [False, True, False]
    assert bool(truncated(5, False, 5)) and not bool(truncated(5, True, 5))


def test_an_episode_is_stepped_between_a_reset_and_its_end():
    model = qcp_envs.make_model("qcp/CoopNav-3-v0", max_cycles=2)
    episode, rng = Episode(model), np.random.default_rng(0)
    idle = np.full(model.n_agents, model.idle_action if model.idle_action is not None else 0)
    with pytest.raises(RuntimeError, match="before reset"):
        episode.advance(idle, rng)
    episode.start(rng)
    _, terminated, cut = episode.advance(idle, rng)
    assert (episode.cycles, terminated, cut) == (1, False, False)
    _, terminated, cut = episode.advance(idle, rng)
    assert cut and not terminated and episode.done
    with pytest.raises(RuntimeError, match="after the episode ended"):
        episode.advance(idle, rng)
    episode.start(rng)
    assert (episode.cycles, episode.done) == (0, False)


def test_a_shell_s_limit_may_be_lowered_and_is_checked():
    team = gym.make("qcp/CoopNav-3-v0").unwrapped
    team.max_cycles = 3
    team.reset(seed=0)
    ends = [team.step(np.zeros(team.model.n_agents, dtype=np.int64))[2:4] for _ in range(3)]
    assert any(ends[-1]) and not any(map(any, ends[:-1]))  # it ends at the lowered limit (truncated or a success)
    parallel = coop_nav_3_v0.parallel_env()
    parallel.max_cycles = 3
    parallel.reset(seed=0)
    for _ in range(3):
        out = parallel.step({a: 0 for a in parallel.agents})
    assert not parallel.agents and (all(out[3].values()) or all(out[2].values()))
    for env in (team, parallel):
        with pytest.raises(ValueError, match="max_cycles must be an integer >= 1"):
            env.max_cycles = 0
