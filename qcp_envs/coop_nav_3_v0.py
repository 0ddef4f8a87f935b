"""CoopNav-3: three robots on a 4x4 grid reach the cells of their colours (paper Sec. IV-B).

``parallel_env(n_agents=4, grid_size=5)`` makes a larger game; see :class:`CoopNavScenario`.
"""

from qcp_envs.parallel_env import game_constructors
from qcp_envs.registration import register_game
from qcp_envs.scenarios.coop_nav import CoopNavScenario
from qcp_envs.vector_env import vector_constructor

DEFAULTS = dict(n_agents=3, grid_size=4)
env, raw_env, parallel_env, team_env = game_constructors(CoopNavScenario, "coop_nav_3_v0", **DEFAULTS)
vector_env = vector_constructor(CoopNavScenario, **DEFAULTS)
register_game("qcp/CoopNav-3-v0", __name__, max_episode_steps=CoopNavScenario.default_max_cycles)

__all__ = ["env", "raw_env", "parallel_env", "team_env", "vector_env", "CoopNavScenario"]
