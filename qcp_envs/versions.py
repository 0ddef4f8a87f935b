"""What a game's id stands for: a fingerprint of the game itself, so that a game changed under the
same id is noticed (run CSVs and reference rows are redone, a saved agent is refused, and
tests/test_versions.py fails until the id is bumped).

A version counts the releases in which a game's model (dynamics, reward, success, starts, default
arguments, spaces) differs from the previous release's; changes between two releases ride on one
pending bump. An old version that is gone is not registered: it is refused naming its successor
(:func:`qcp_envs.registration.successor`).
"""

from __future__ import annotations

import functools
import hashlib
import re
from typing import Any

import numpy as np

from qcp_envs.core import Scenario


def _draws(game: Scenario) -> tuple[np.ndarray, ...]:
    """Four starts drawn with a fixed generator and one random joint step from them: next states,
    rewards, success. The model is left as it was (its own generators untouched, not closed)."""
    rng = np.random.default_rng(0)
    starts = game.sample_initial_states(rng, 4)
    actions = rng.integers(0, game.n_actions, size=(4, game.n_agents))
    nxt, reward, success = game.dynamics(starts, actions)
    return starts, nxt, reward, np.asarray(success).astype(np.int8)


def _digest(parts) -> str:
    digest = hashlib.sha1()
    for part in parts:
        digest.update(np.ascontiguousarray(part).tobytes())
    return digest.hexdigest()[:12]


def model_fingerprint(game: Scenario) -> str:
    """A digest of a game's model: the raw bytes of :func:`_draws` (four starts and one step)."""
    return _digest(_draws(game))


def model_digest(game: Scenario, decimals: int = 9) -> str:
    """:func:`model_fingerprint`'s draws with every number rounded to ``decimals`` places: the same
    on any CPU, where the raw bytes of a game with trigonometry are not (numpy's SIMD ``arccos`` /
    ``arctan2`` differ in the last bit between machines), so a test can pin it."""
    *floats, success = _draws(game)
    return _digest([np.round(np.asarray(f, dtype=np.float64), decimals) + 0.0 for f in floats] + [success])


@functools.lru_cache(maxsize=None)
def game_fingerprint(env_id: str) -> str:
    """:func:`model_fingerprint` of the registered game ``env_id`` with its default arguments: a
    game changed under the same id (another release, an edited scenario, re-registered keywords)
    gets a new digest, so its runs and reference rows are redone rather than resumed. One model
    build per id and process. (Part of every run's ``spec_hash``: widening it would make every out
    folder, the record's included, redo all its runs.)"""
    from qcp_envs.registration import make_model

    game = make_model(env_id)
    try:
        return model_fingerprint(game)
    finally:
        game.close()


def game_pin(env_id: str) -> dict[str, Any]:
    """What tests/data/game_versions.json pins of a registered id: its model's :func:`model_digest`
    (rounded, so the pin holds on any CPU), its team spaces (observation bounds, action sizes) and
    its episode cap."""
    import gymnasium

    from qcp_envs.registration import make_model

    env, model = gymnasium.make(env_id), make_model(env_id)
    try:
        return {"model_digest": model_digest(model), "observation_low": env.observation_space.low.tolist(),
                "observation_high": env.observation_space.high.tolist(),
                "action_nvec": env.action_space.nvec.tolist(), "max_episode_steps": env.spec.max_episode_steps}
    finally:
        env.close()
        model.close()


def check_saved_fingerprint(saved: Any, game: Scenario | None, source: Any, env_id: Any = None) -> str | None:
    """A saved agent's ``game_fingerprint`` (its game's :func:`model_digest`; None in files saved
    before it was recorded): a ValueError
    naming ``source`` when it is not a fingerprint or, given the ``game`` made from the file's own
    id, when that game is not the one the agent was saved with (the game changed under its id)."""
    if saved is None:
        return None
    if not isinstance(saved, str) or not re.fullmatch(r"[0-9a-f]{1,64}", saved):
        from qcp_envs.checks import excerpt

        raise ValueError(f"{source}: its game_fingerprint {excerpt(saved)} is not a fingerprint (hex digits)")
    if game is not None:
        now = model_digest(game)  # rounded: an agent saved on another CPU loads
        if now != saved:
            raise ValueError(f"{source}: its game {env_id!r} is not the game it was saved with (fingerprint {saved}, "
                             f"the registered game's {now}): the game changed under its id; retrain, or pass env= "
                             "knowingly")
    return saved


__all__ = ["model_fingerprint", "model_digest", "game_fingerprint", "game_pin", "check_saved_fingerprint"]
