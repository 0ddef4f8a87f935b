"""DoorPassing: two robots swap sides through a one-robot door (paper Sec. IV-D).

See :class:`DoorPassingScenario` for the keyword arguments.
"""

from qcp_envs.parallel_env import game_constructors
from qcp_envs.registration import register_game
from qcp_envs.scenarios.door_passing import DoorPassingScenario
from qcp_envs.vector_env import vector_constructor

env, raw_env, parallel_env, team_env = game_constructors(DoorPassingScenario, "door_passing_v1")
vector_env = vector_constructor(DoorPassingScenario)
register_game("qcp/DoorPassing-v1", __name__, max_episode_steps=DoorPassingScenario.default_max_cycles)

__all__ = ["env", "raw_env", "parallel_env", "team_env", "vector_env", "DoorPassingScenario"]
