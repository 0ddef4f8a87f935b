"""qcp_envs: the cooperative multi-robot games of Q-CP (Riccio, Capobianco, Nardi, ICRA 2018).

Importing the package registers every game with Gymnasium (team view and vector env) and PettingZoo::

    import gymnasium as gym, qcp_envs
    env = gym.make("qcp/DoorPassing-v0")
    envs = gym.make_vec("qcp/DoorPassing-v0", num_envs=8, vectorization_mode="vector_entry_point")
    from qcp_envs import door_passing_v0
    par = door_passing_v0.parallel_env()

A game of your own registers the same way (:func:`register_game`, docs/planning_model.md) and then
works wherever a built-in one does.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from qcp_envs.core import Scenario, StepResult
from qcp_envs.registration import BUILTIN_GAMES, make_model, make_team_env, register_game

try:
    __version__ = version("qcp-bench")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0"

#: Gymnasium / PettingZoo id -> module of the built-in games.
GAMES = dict(BUILTIN_GAMES)

# each game module registers its id on import, as a third-party game module does
from qcp_envs import coop_nav_3_v0, door_passing_v0, youbot_handover_v0  # noqa: E402,F401

__all__ = ["GAMES", "Scenario", "StepResult", "make_model", "make_team_env", "register_game", "__version__"]
