"""Check a game of your own the way the benchmark's games are checked: its API.

    from qcp_envs.testing import check_game
    check_game("my/Rendezvous-v0")          # a registered id (import the module that registers it first)

:func:`check_game` runs, on a registered qcp game:

* Gymnasium's ``check_env`` and Stable-Baselines3's ``check_env`` on the team env;
* PettingZoo's ``parallel_api_test``, ``api_test``, ``parallel_seed_test``, ``seed_test`` and
  ``state_test`` on its parallel and AEC envs;
* its vector env (``gym.make_vec``'s vector entry point) against Gymnasium's ``SyncVectorEnv``,
  step for step, in every autoreset mode (:func:`vector_matches_sync`).
* its card metadata (:func:`qcp_envs.cards.metadata_problems`): what the game states of itself for
  its card (action names and meanings, feature units, the ``:param`` lines of its keyword
  arguments, its version history) agrees with the game; what it does not state is no failure.

That is the game's side, as Gymnasium's ``check_env`` and PettingZoo's ``api_test`` are theirs.
The benchmark's agents on the game (a planner and a learner that train, save and load) are a layer
above the games, so the check that adds them is :func:`baselines.testing.check_game`, with the same
name and these checks first; this module imports nothing of the packages above ``qcp_envs``
(tests/test_imports.py).

It raises an ``AssertionError`` (or the checker's own error) naming the check that failed, and
returns the names of the checks that passed. Needs the package's ``dev`` dependencies only for
PettingZoo's test module, which PettingZoo ships.
"""

from __future__ import annotations

from typing import Any, Callable, Iterable

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode


def _same_info(a: dict, b: dict, where: Any) -> None:
    assert a.keys() == b.keys(), (where, a.keys(), b.keys())
    for key in a:
        if key == "final_obs":
            assert all((x is None and y is None) or np.array_equal(x, y) for x, y in zip(a[key], b[key])), where
        elif isinstance(a[key], dict):
            _same_info(a[key], b[key], (where, key))
        else:
            assert a[key].dtype == b[key].dtype and np.array_equal(a[key], b[key]), (where, key)


def vector_matches_sync(env_id: str, mode: AutoresetMode, steps: int = 40, seed: int = 1, num_envs: int = 4,
                        **kwargs: Any) -> int:
    """Step ``gym.make_vec(env_id)``'s vector entry point and Gymnasium's SyncVectorEnv with the
    same seeds and actions, asserting identical results; returns the episode ends seen."""
    from qcp_envs.vector_env import TeamVectorEnv

    vec = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="vector_entry_point", autoreset_mode=mode,
                       **kwargs)
    sync = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": mode}, **kwargs)
    try:
        assert isinstance(vec.unwrapped, TeamVectorEnv) and vec.metadata["autoreset_mode"] is mode
        assert vec.single_observation_space == sync.single_observation_space
        assert vec.single_action_space == sync.single_action_space
        obs_v, info_v = vec.reset(seed=seed)
        obs_s, info_s = sync.reset(seed=seed)
        assert np.array_equal(obs_v, obs_s) and info_v == info_s == {}
        vec.action_space.seed(seed)
        ends = 0
        for t in range(steps):
            actions = vec.action_space.sample()
            out_v, out_s = vec.step(actions), sync.step(actions)
            for name, x, y in zip(("obs", "rewards", "terminations", "truncations"), out_v[:4], out_s[:4]):
                assert x.dtype == y.dtype and np.array_equal(x, y), (t, name, x, y)
            _same_info(out_v[4], out_s[4], t)
            ended = out_v[2] | out_v[3]
            ends += int(ended.sum())
            if mode is AutoresetMode.DISABLED and ended.any():
                obs_v, _ = vec.reset(options={"reset_mask": ended.copy()})
                obs_s, _ = sync.reset(options={"reset_mask": ended.copy()})
                assert np.array_equal(obs_v, obs_s)
    finally:
        vec.close()
        sync.close()
    return ends


def card_metadata_agrees(env_id: str) -> None:
    """An AssertionError listing what the game ``env_id`` states of itself for its card that does not
    agree with the game (:func:`qcp_envs.cards.metadata_problems`)."""
    from qcp_envs.cards import metadata_problems
    from qcp_envs.registration import make_model

    model = make_model(env_id)
    try:
        problems = metadata_problems(model, env_id)
    finally:
        model.close()
    assert not problems, "; ".join(problems)


def check_game(env_id: str, smoke: bool = False, *,
               more_checks: Iterable[tuple[str, Callable[[], Any]]] = ()) -> list[str]:
    """Run every check of the module docstring on the registered game ``env_id``, then
    ``more_checks`` (``(name, check)`` pairs: :func:`baselines.testing.check_game` adds its agents
    this way); returns the names of the checks, all passed (the first failure raises, naming its
    check).

    ``smoke=True`` asked this function for the planner and learner runs, which are
    :func:`baselines.testing.check_game`'s now: it raises a TypeError saying so, rather than pass
    without them."""
    if smoke:
        raise TypeError("qcp_envs.testing.check_game checks the game's API only; the planner and learner smoke runs "
                        "are a layer up: `from baselines.testing import check_game` runs these checks and them")
    import pettingzoo
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, seed_test, state_test
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    from qcp_envs.registration import make_team_env

    make_team_env(env_id).close()  # a clear error for an id that is not a qcp game
    for kind, registry in (("parallel", pettingzoo.parallel_registry), ("aec", pettingzoo.aec_registry)):
        assert env_id in registry, f"{env_id!r} is not registered with pettingzoo.register({kind!r}, ...)"

    def parallel(**kw):
        return pettingzoo.make("parallel", env_id, **kw)

    def aec(**kw):
        return pettingzoo.make("aec", env_id, **kw)

    checks = [
        ("gymnasium check_env", lambda: gym_check_env(gym.make(env_id).unwrapped, skip_render_check=True)),
        ("stable-baselines3 check_env", lambda: sb3_check_env(gym.make(env_id), warn=True)),
        ("pettingzoo parallel_api_test", lambda: parallel_api_test(parallel(), num_cycles=100)),
        ("pettingzoo api_test", lambda: api_test(aec(), num_cycles=100)),
        ("pettingzoo parallel_seed_test", lambda: parallel_seed_test(parallel, num_cycles=50)),
        ("pettingzoo seed_test", lambda: seed_test(aec, num_cycles=50)),
        ("pettingzoo state_test", lambda: state_test(aec(), parallel(), num_cycles=20)),
        *[(f"vector env = SyncVectorEnv ({mode.value})", lambda mode=mode: vector_matches_sync(env_id, mode))
          for mode in AutoresetMode],
        ("card metadata", lambda: card_metadata_agrees(env_id)),
        *more_checks,
    ]
    passed = []
    for name, check in checks:
        try:
            check()
        except AssertionError as exc:
            raise AssertionError(f"check_game({env_id!r}): {name} failed: {exc}") from exc
        passed.append(name)
    return passed


__all__ = ["check_game", "vector_matches_sync", "card_metadata_agrees"]
