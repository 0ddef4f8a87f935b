"""YoubotHandover: two KUKA youBots in PyBullet bring their end-effectors together for a hand-over
while keeping their bases 1 m apart (paper Sec. IV-C).

See :class:`YoubotHandoverScenario` for the keyword arguments.
"""

from qcp_envs.parallel_env import game_constructors
from qcp_envs.registration import register_game
from qcp_envs.scenarios.youbot_handover import YoubotHandoverScenario
from qcp_envs.vector_env import vector_constructor

env, raw_env, parallel_env, team_env = game_constructors(YoubotHandoverScenario, "youbot_handover_v0")
vector_env = vector_constructor(YoubotHandoverScenario)
register_game("qcp/YoubotHandover-v0", __name__, max_episode_steps=YoubotHandoverScenario.default_max_cycles)

__all__ = ["env", "raw_env", "parallel_env", "team_env", "vector_env", "YoubotHandoverScenario"]
