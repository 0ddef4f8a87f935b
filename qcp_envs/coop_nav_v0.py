"""CoopNav with N = 2 to 8 robots: the team-size game of the scaling experiment
(eval/experiments/scaling.yaml, docs/benchmark.md, "Scaling").

``parallel_env(n_agents=6)`` gives 6 robots on the grid of :func:`grid_for` (6x6), and each size
has its registered id ``qcp/CoopNav-N-v0`` (``qcp/CoopNav-3-v0`` stays the paper's game in
:mod:`qcp_envs.coop_nav_3_v0`: the same scenario on the same 4x4 grid, the record's id).

The grid rule: the smallest square grid whose robot density ``N / g**2`` is at most CoopNav-3's
3/16, ``g(N) = ceil(sqrt(16 N / 3))``. It keeps the crowding (and so the collision rate) at or
below the paper's game's at every size, so that what varies is the team, not the congestion; it
keeps N = 3 on the paper's 4x4; and the grid grows only as sqrt(N), so the mean distance to a
target (2 (g**2 - 1) / (3 g) cells per robot: 2.5 at g = 4, 4.6 at g = 7) still fits the 50-step
episodes. A fixed 4x4 grid would reach density 0.5 at N = 8 and confound team size with crowding.
"""

from __future__ import annotations

import math
from typing import Any

from qcp_envs.checks import check_positive_int
from qcp_envs.parallel_env import game_constructors
from qcp_envs.registration import BUILTIN_GAME_KWARGS, register_game
from qcp_envs.scenarios.coop_nav import CoopNavScenario
from qcp_envs.vector_env import vector_constructor

#: the registered team sizes (``qcp/CoopNav-N-v0``)
TEAM_SIZES = range(2, 9)
#: the density the grid rule keeps to: CoopNav-3's 3 robots on 16 cells
MAX_DENSITY = 3 / 16


def grid_for(n_agents: int) -> int:
    """The grid side for ``n_agents`` robots: ``ceil(sqrt(16 N / 3))``, the smallest square grid
    with density ``N / g**2 <= 3/16`` (2, 3 -> 4; 4 -> 5; 5, 6 -> 6; 7, 8 -> 7). Defined for
    1 to 16 robots (a ValueError otherwise)."""
    n = check_positive_int("n_agents", n_agents)
    if n > 16:
        raise ValueError(f"grid_for is defined for 1 to 16 robots, got n_agents={n_agents}")
    g = max(2, math.isqrt(16 * n // 3))
    while n * 16 > 3 * g * g:  # exact in integers: n / g**2 <= 3/16
        g += 1
    return g


def env_id(n_agents: int) -> str:
    """The registered id of the ``n_agents``-robot game, ``qcp/CoopNav-N-v0``."""
    return f"qcp/CoopNav-{check_positive_int('n_agents', n_agents)}-v0"


def coop_nav(n_agents: int = 3, grid_size: int | None = None, **kwargs: Any) -> CoopNavScenario:
    """A :class:`CoopNavScenario` of ``n_agents`` robots, on ``grid_size`` (default: :func:`grid_for`)."""
    return CoopNavScenario(n_agents, grid_for(n_agents) if grid_size is None else grid_size, **kwargs)


env, raw_env, parallel_env, team_env = game_constructors(coop_nav, "coop_nav_v0")  # type: ignore[arg-type]
vector_env = vector_constructor(coop_nav)  # type: ignore[arg-type]
for _n in TEAM_SIZES:
    if _n != 3:  # CoopNav-3 is registered by qcp_envs.coop_nav_3_v0
        register_game(env_id(_n), __name__, max_episode_steps=CoopNavScenario.default_max_cycles,
                      kwargs=BUILTIN_GAME_KWARGS[env_id(_n)])
del _n

__all__ = ["env", "raw_env", "parallel_env", "team_env", "vector_env", "coop_nav", "grid_for", "env_id",
           "TEAM_SIZES", "MAX_DENSITY", "CoopNavScenario"]
