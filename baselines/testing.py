"""Check a game of your own with the benchmark's agents on it, the way the benchmark's games are
checked:

    from baselines.testing import check_game
    check_game("my/Rendezvous-v0")          # a registered id (import the module that registers it first)

:func:`check_game` runs :func:`qcp_envs.testing.check_game` (the game's API: Gymnasium's and
SB3's env checkers, PettingZoo's API, seed and state tests, the vector env against
``SyncVectorEnv``), then, with ``smoke=True``, a planner (vanilla-UCT) and a learner (PPO) trained
for a few steps on the game, saved, loaded back and asked for the same actions
(:func:`agents_train_save_and_load`). The game's checks live with the games; this one is here
because it needs the agents, which are a layer above them.
"""

from __future__ import annotations

import tempfile

import gymnasium as gym
import numpy as np

from baselines.registry import load_agent, make_agent
from qcp_envs import testing as game_testing

#: the name of the agents' check in :func:`check_game`'s list of passed checks
AGENTS_CHECK = "a planner and a learner train, save and load"


def agents_train_save_and_load(env_id: str) -> None:
    """A planner (vanilla-UCT) and a learner (PPO) train a few steps on ``env_id``, log a history of
    normalized rewards in [0, 1], save, load back and act as before (AssertionError otherwise)."""
    obs = np.stack([gym.make(env_id).reset(seed=s)[0] for s in range(3)])
    with tempfile.TemporaryDirectory() as folder:
        for name, kwargs, steps in (("vanilla-uct", dict(policy_steps=2, n_simulations=4, rollout={"length": 2}), 4),
                                    ("ppo", dict(n_envs=2, n_steps=16, batch_size=32, n_epochs=1, log_every=30), 60)):
            agent = make_agent(name, env_id, seed=0, **kwargs)
            agent.learn(steps)
            assert agent.history and all(0 <= h["normalized_reward"] <= 1 for h in agent.history), name
            act = (lambda a: a.predict(obs, deterministic=True)[0]) if name != "ppo" else (lambda a: a.predict_joint(obs))
            joint = act(agent)
            agent.save(f"{folder}/{name}")
            assert np.array_equal(act(load_agent(name, f"{folder}/{name}", env=env_id)), joint), name


def check_game(env_id: str, smoke: bool = True) -> list[str]:
    """Every check of :func:`qcp_envs.testing.check_game` on the registered game ``env_id``, then
    (``smoke=True``) :func:`agents_train_save_and_load`; returns the names of the checks, all
    passed (the first failure raises an ``AssertionError`` naming its check)."""
    more = [(AGENTS_CHECK, lambda: agents_train_save_and_load(env_id))] if smoke else []
    return game_testing.check_game(env_id, more_checks=more)


__all__ = ["check_game", "agents_train_save_and_load", "AGENTS_CHECK"]
