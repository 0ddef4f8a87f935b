"""qcp_envs: the cooperative multi-robot games of Q-CP (Riccio, Capobianco, Nardi, ICRA 2018).

Importing the package registers every game with Gymnasium (team view) and PettingZoo::

    import gymnasium as gym, qcp_envs
    env = gym.make("qcp/DoorPassing-v0")
    from qcp_envs import door_passing_v0
    par = door_passing_v0.parallel_env()
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

from qcp_envs.core import Scenario, StepResult

try:
    __version__ = version("qcp-bench")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0"

#: Gymnasium / PettingZoo id -> module of the game.
GAMES = {
    "qcp/CoopNav-3-v0": "qcp_envs.coop_nav_3_v0",
    "qcp/YoubotHandover-v0": "qcp_envs.youbot_handover_v0",
    "qcp/DoorPassing-v0": "qcp_envs.door_passing_v0",
}


def _register() -> None:
    import gymnasium

    for env_id, module in GAMES.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=f"{module}:team_env", disable_env_checker=False)
    try:
        import pettingzoo
    except ImportError:  # pragma: no cover - pettingzoo is a dependency
        return
    register = getattr(pettingzoo, "register", None)
    if register is None:  # PettingZoo before 1.25 has no registry
        return
    for env_id, module in GAMES.items():
        if env_id not in pettingzoo.parallel_registry:
            register("parallel", env_id, entry_point=f"{module}:parallel_env")
        if env_id not in pettingzoo.aec_registry:
            register("aec", env_id, entry_point=f"{module}:env")


def make_model(env_id: str, **kwargs) -> Scenario:
    """The pure planning model of a registered game, e.g. ``make_model("qcp/CoopNav-3-v0")``."""
    import importlib

    if env_id not in GAMES:
        raise ValueError(f"unknown game {env_id!r}; the games are {list(GAMES)}")
    return importlib.import_module(GAMES[env_id]).team_env(**kwargs).model


_register()

__all__ = ["GAMES", "Scenario", "StepResult", "make_model", "__version__"]
