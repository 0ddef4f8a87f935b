"""Games by id: registering a game module with Gymnasium and PettingZoo, and finding a registered
game's team env and planning model (built-in or third-party alike)."""

from __future__ import annotations

from typing import Any

import gymnasium

from qcp_envs.core import Scenario
from qcp_envs.checks import check_positive_int, excerpt

#: the built-in games: Gymnasium / PettingZoo id -> module (each module registers itself on import)
BUILTIN_GAMES = {
    "qcp/CoopNav-3-v0": "qcp_envs.coop_nav_3_v0",
    "qcp/YoubotHandover-v0": "qcp_envs.youbot_handover_v0",
    "qcp/DoorPassing-v1": "qcp_envs.door_passing_v1",
    **{f"qcp/CoopNav-{n}-v0": "qcp_envs.coop_nav_v0" for n in (2, 4, 5, 6, 7, 8)},
}
#: the keyword arguments a built-in id passes to its module (the spec's ``kwargs``): the team sizes of
#: :mod:`qcp_envs.coop_nav_v0`, each on the grid of its rule (``coop_nav_v0.grid_for``; tests check they
#: agree), written out so that ``import qcp_envs`` imports no game
BUILTIN_GAME_KWARGS: dict[str, dict[str, Any]] = {
    f"qcp/CoopNav-{n}-v0": {"n_agents": n, "grid_size": g} for n, g in ((2, 4), (4, 5), (5, 6), (6, 6), (7, 7), (8, 7))
}
#: their episode caps (each scenario's ``default_max_cycles``; tests/test_envs.py checks they agree), so
#: that ``import qcp_envs`` registers the ids without importing the games (numba, pybullet): a module is
#: imported by the first ``make`` of its id
BUILTIN_EPISODE_STEPS = {"qcp/CoopNav-3-v0": 50, "qcp/YoubotHandover-v0": 100, "qcp/DoorPassing-v1": 40,
                         **{f"qcp/CoopNav-{n}-v0": 50 for n in (2, 4, 5, 6, 7, 8)}}

#: the game modules the caller named as ``MODULE:ID`` in this process (:func:`import_game_module`),
#: which a sweep's worker processes import too
CALLER_GAME_MODULES: list[str] = []

#: the built-in ids that are gone, each refused (never registered) with a message naming its successor
#: (:func:`successor`): ``qcp/DoorPassing-v0`` was release 0.1.0's continuous door room
RETIRED_GAMES = {"qcp/DoorPassing-v0": "qcp/DoorPassing-v1"}

HOW_TO_REGISTER = "a game of your own is found once the module that registers it is imported (docs/planning_model.md)"


#: what a game module must define for :func:`register_game`'s entry points
GAME_ENTRY_POINTS = ("team_env", "vector_env", "parallel_env", "env")


def register_game(env_id: str, module: str, *, max_episode_steps: int,
                  kwargs: dict[str, Any] | None = None) -> None:
    """Register the game module ``module`` (one made with
    :func:`~qcp_envs.parallel_env.game_constructors` and
    :func:`~qcp_envs.vector_env.vector_constructor`) under ``env_id``. Exactly::

        gymnasium.register(env_id, entry_point=f"{module}:team_env",
                           vector_entry_point=f"{module}:vector_env", max_episode_steps=max_episode_steps)
        pettingzoo.register("parallel", env_id, entry_point=f"{module}:parallel_env", max_cycles=max_episode_steps)
        pettingzoo.register("aec", env_id, entry_point=f"{module}:env", max_cycles=max_episode_steps)

    each with ``kwargs=kwargs`` when given: keyword arguments every ``make`` of the id passes to the
    module's functions (a caller's own keywords win), so that one module serves several ids, as
    ``qcp_envs.coop_nav_v0`` serves ``qcp/CoopNav-N-v0`` with ``kwargs={"n_agents": N, ...}``
    (an id already registered is left as it is, so re-importing the module is harmless). The
    module is checked at the call: a ValueError names what it lacks.
    """
    import importlib

    steps = check_positive_int("max_episode_steps", max_episode_steps)
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"env_id must be a gymnasium id such as 'my/Game-v0', got {env_id!r}")
    try:  # what the entry points will name must be there now, not at the first make()
        game = importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"register_game({env_id!r}, {module!r}): cannot import the module {module!r} ({exc})") from None
    missing = [name for name in GAME_ENTRY_POINTS if not callable(getattr(game, name, None))]
    if missing:
        raise ValueError(f"register_game({env_id!r}, {module!r}): the module has no {', '.join(missing)}; a game "
                         "module defines env, parallel_env and team_env (qcp_envs.parallel_env.game_constructors) "
                         "and vector_env (qcp_envs.vector_env.vector_constructor) before it calls register_game "
                         "(docs/planning_model.md)")
    if kwargs is not None and (not isinstance(kwargs, dict) or not all(isinstance(k, str) for k in kwargs)):
        raise ValueError(f"register_game({env_id!r}, ...): kwargs must be a dict of keyword arguments, "
                         f"got {excerpt(kwargs)}")
    _register_ids(env_id, module, steps, kwargs)


def _register_ids(env_id: str, module: str, steps: int, kwargs: dict[str, Any] | None = None) -> None:
    """The registry entries of :func:`register_game`, by name only (nothing is imported)."""
    import pettingzoo

    extra = {} if not kwargs else {"kwargs": dict(kwargs)}
    if env_id not in gymnasium.registry:
        gymnasium.register(id=env_id, entry_point=f"{module}:team_env", vector_entry_point=f"{module}:vector_env",
                           max_episode_steps=steps, **extra)
    if env_id not in pettingzoo.parallel_registry:
        pettingzoo.register("parallel", env_id, entry_point=f"{module}:parallel_env", max_cycles=steps, **extra)
    if env_id not in pettingzoo.aec_registry:
        pettingzoo.register("aec", env_id, entry_point=f"{module}:env", max_cycles=steps, **extra)


def register_builtin_games() -> None:
    """Register the built-in games' ids; their modules are imported when first made."""
    for env_id, module in BUILTIN_GAMES.items():
        _register_ids(env_id, module, BUILTIN_EPISODE_STEPS[env_id], BUILTIN_GAME_KWARGS.get(env_id))


def successor(env_id: Any) -> str | None:
    """The registered id that replaced ``env_id``, an old version of a game that is not registered
    (``successor("qcp/DoorPassing-v0") == "qcp/DoorPassing-v1"``), else None: the highest version
    registered under the same namespace and name, when it is higher than ``env_id``'s."""
    from gymnasium.envs.registration import find_highest_version, get_env_id, parse_env_id

    if not isinstance(env_id, str) or env_id in gymnasium.registry:
        return None
    try:
        namespace, name, version = parse_env_id(env_id)
    except gymnasium.error.Error:
        return None
    highest = find_highest_version(namespace, name)
    if version is None or highest is None or highest <= version:
        return None
    return get_env_id(namespace, name, highest)


def old_version_message(env_id: str, new: str) -> str:
    """What an old version of a game is told, wherever it is named (one line)."""
    return f"{env_id!r} is an old version of a game that changed: it is {new!r} now (see its card's version history)"


def make_team_env(env_id: str, **kwargs: Any) -> gymnasium.Env:
    """``gym.make(env_id, **kwargs)`` for the id of a qcp game (any env whose unwrapped env is a
    :class:`~qcp_envs.team_env.TeamEnv`), or a ValueError that says what the id is instead."""
    from qcp_envs.team_env import TeamEnv

    if not isinstance(env_id, str):
        raise ValueError(f"a game id must be a string such as 'qcp/CoopNav-3-v0', got {env_id!r}")
    new = successor(env_id)  # gymnasium's DeprecatedEnv, said before gymnasium logs a warning too
    if new is not None:
        raise ValueError(f"{old_version_message(env_id, new)}; make {new!r}")
    try:
        env = gymnasium.make(env_id, **kwargs)
    except (gymnasium.error.Error, ModuleNotFoundError) as exc:
        raise ValueError(f"unknown game {env_id!r} ({exc}); the built-in games are {list(BUILTIN_GAMES)}, and "
                         f"{HOW_TO_REGISTER}") from None
    if not isinstance(env.unwrapped, TeamEnv):
        kind = type(env.unwrapped).__name__
        env.close()
        raise ValueError(f"{env_id!r} is a Gymnasium env ({kind}) but not a qcp game: its env is not a "
                         "qcp_envs TeamEnv over a Scenario (docs/planning_model.md)")
    return env


def import_game_module(env_arg: str) -> str:
    """The caller's ``MODULE:ID`` (a command line's ``--env``, code's own choice): import MODULE,
    which registers ID, searching the current folder first as ``python -m`` does (an installed
    console script such as ``qcp-train`` does not put it on ``sys.path``); returns ID. A plain id
    is returned as it is. Never for an id read from a file (:func:`check_file_env_id`)."""
    import importlib
    import os
    import sys

    if not isinstance(env_arg, str) or ":" not in env_arg:
        return env_arg
    module, _, env_id = env_arg.partition(":")
    if os.getcwd() not in sys.path and "" not in sys.path:  # kept, as python -m keeps it
        sys.path.insert(0, os.getcwd())
    try:
        importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"cannot import {module!r}, the game module of {env_arg!r}: {exc}") from None
    if module not in CALLER_GAME_MODULES:
        CALLER_GAME_MODULES.append(module)
    return env_id


def check_file_env_id(env_id: Any, source: Any, *, remedy: str = "") -> str:
    """An env id read from a file (a saved agent, a checkpoint, experiment.json, a run CSV) as a
    Gymnasium id that is registered in this process, or a ValueError naming ``source``: a file's
    id is data, never a module to import, so gymnasium's ``MODULE:ID`` form (which imports MODULE)
    is refused and an id that is not registered is not looked for (import the module that
    registers it, or pass the env yourself). An old version of a registered game is refused
    naming its successor (:func:`successor`), then ``remedy`` (default: name the successor)."""
    shown = excerpt(env_id)
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"{source}: its game id {shown} is not a gymnasium id such as 'qcp/CoopNav-3-v0'")
    if ":" in env_id:
        raise ValueError(f"{source}: its game id {shown} has the MODULE:ID form, which imports MODULE; an id read "
                         "from a file never imports anything: import the game's module yourself (or give "
                         "MODULE:ID on the command line), or pass env=")
    new = successor(env_id)
    if new is not None:
        remedy = remedy or f"name {new!r} (a result of the old game is not one of the new)"
        raise ValueError(f"{source}: its game {old_version_message(env_id, new)}; {remedy}")
    if env_id not in gymnasium.registry:
        raise ValueError(f"{source}: its game {shown} is not registered in this process; the built-in games are "
                         f"{list(BUILTIN_GAMES)}, and {HOW_TO_REGISTER}; or pass env=")
    return env_id


def make_team_env_from_file(env_id: Any, source: Any, **kwargs: Any) -> gymnasium.Env:
    """:func:`make_team_env` for an id read from a file (:func:`check_file_env_id`): nothing is
    imported but the registered game's own module."""
    return make_team_env(check_file_env_id(env_id, source), **kwargs)


def make_model(env_id: str, **kwargs: Any) -> Scenario:
    """The pure planning model of a registered game, e.g. ``make_model("qcp/CoopNav-3-v0")``;
    keyword arguments go to the game (``make_model("qcp/CoopNav-3-v0", n_agents=4)``)."""
    return make_team_env(env_id, **kwargs).unwrapped.model


__all__ = ["BUILTIN_GAMES", "BUILTIN_GAME_KWARGS", "RETIRED_GAMES", "successor", "register_game", "make_team_env",
           "make_team_env_from_file", "check_file_env_id", "import_game_module", "make_model"]
