"""YoubotHandover: two KUKA youBots in PyBullet bring their end-effectors together for a hand-over
while keeping their bases 1 m apart (paper Sec. IV-C).

See :class:`YoubotHandoverScenario` for the keyword arguments.
"""

from qcp_envs.parallel_env import game_constructors
from qcp_envs.scenarios.youbot_handover import YoubotHandoverScenario

env, raw_env, parallel_env, team_env = game_constructors(YoubotHandoverScenario, "youbot_handover_v0")

__all__ = ["env", "raw_env", "parallel_env", "team_env", "YoubotHandoverScenario"]
