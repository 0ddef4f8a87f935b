"""qcp_envs: the cooperative multi-robot games of Q-CP (Riccio, Capobianco, Nardi, ICRA 2018).

Importing the package registers every game with Gymnasium (team view and vector env) and PettingZoo::

    import gymnasium as gym, qcp_envs
    env = gym.make("qcp/DoorPassing-v1")
    envs = gym.make_vec("qcp/DoorPassing-v1", num_envs=8, vectorization_mode="vector_entry_point")
    from qcp_envs import door_passing_v1
    par = door_passing_v1.parallel_env()

A game of your own registers the same way (:func:`register_game`, docs/planning_model.md) and then
works wherever a built-in one does.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from qcp_envs.core import GameVersion, Scenario, StepResult
from qcp_envs.registration import (BUILTIN_GAMES, check_file_env_id, import_game_module, make_model, make_team_env,
                                   make_team_env_from_file, register_builtin_games, register_game)

try:
    __version__ = version("qcp-bench")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0"

#: Gymnasium / PettingZoo id -> module of the built-in games.
GAMES = dict(BUILTIN_GAMES)

# the ids are registered now, the game modules (numba kernels, pybullet) imported by their first make()
# or by name: ``from qcp_envs import door_passing_v1`` or ``qcp_envs.door_passing_v1``
register_builtin_games()
# and the retired modules, whose constructors raise naming their successor (door_passing_v0)
_GAME_MODULES = {module.rsplit(".", 1)[1] for module in BUILTIN_GAMES.values()} | {"door_passing_v0"}


def __getattr__(name: str):
    if name in _GAME_MODULES:
        import importlib

        return importlib.import_module(f"qcp_envs.{name}")
    raise AttributeError(f"module 'qcp_envs' has no attribute {name!r}")

__all__ = ["GAMES", "Scenario", "GameVersion", "StepResult", "make_model", "make_team_env", "make_team_env_from_file", "check_file_env_id",
           "import_game_module", "register_game", "__version__"]
