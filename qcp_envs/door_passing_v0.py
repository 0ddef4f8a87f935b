"""Deprecated: ``qcp/DoorPassing-v0`` was release 0.1.0's continuous door room, whose code is gone.
The door of today is :mod:`qcp_envs.door_passing_v1` (``qcp/DoorPassing-v1``; its version history
is on the game's card). This module registers nothing, and each of its constructors raises
:class:`gymnasium.error.DeprecatedEnv` naming its successor, as PettingZoo's deprecated modules do.
"""

from gymnasium.error import DeprecatedEnv

MESSAGE = ("qcp_envs.door_passing_v0 (qcp/DoorPassing-v0, release 0.1.0's continuous door) is gone: the game "
           "changed and is qcp_envs.door_passing_v1 (qcp/DoorPassing-v1) now")


def _deprecated(*args, **kwargs):
    raise DeprecatedEnv(MESSAGE)


env = raw_env = parallel_env = team_env = vector_env = _deprecated

__all__ = ["env", "raw_env", "parallel_env", "team_env", "vector_env"]
