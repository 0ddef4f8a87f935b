"""DoorPassing: two robots swap sides through a one-robot door (paper Sec. IV-D).

See :class:`DoorPassingScenario` for the keyword arguments.
"""

from qcp_envs.parallel_env import game_constructors
from qcp_envs.scenarios.door_passing import DoorPassingScenario

env, raw_env, parallel_env, team_env = game_constructors(DoorPassingScenario, "door_passing_v0")

__all__ = ["env", "raw_env", "parallel_env", "team_env", "DoorPassingScenario"]
