"""CoopNav: robots on a grid, each must reach the cell of its own colour without colliding
(paper Sec. IV-B, "Cooperative Navigation"; CoopNav-3 is 3 robots on a 4x4 grid).

State = features = ``[r_x, r_y, t_x, t_y]`` per robot (cells as floats), the paper's 12 features
for three robots. Moves are simultaneous; a robot whose move would leave the grid stays; robots
that would end in the same cell, or swap cells, collide: they stay where they were, and every
robot that collided costs the team ``collision_penalty / n_agents`` of that step's reward.
"""

from __future__ import annotations

import numpy as np

from qcp_envs.core import GameVersion, Scenario
from qcp_envs.checks import check_positive_float, check_positive_int, check_probability
from typing import NamedTuple

from qcp_envs.kernels import GameKernel, model_of, njit, register_kernel, state_features
from qcp_envs.rendering import Canvas, agent_colour

# noop, up, down, right, left as (dx, dy) with y pointing up.
MOVES = np.array([[0, 0], [0, 1], [0, -1], [1, 0], [-1, 0]], dtype=np.float64)


class CoopNavScenario(Scenario):
    """Cooperative navigation on a ``grid_size x grid_size`` grid.

    :param n_agents: number of robots (CoopNav-3: 3).
    :param grid_size: cells per side (CoopNav-3: 4); needs ``grid_size**2 >= n_agents``.
    :param distance_scale: reward is ``1 / (1 + D / (distance_scale * n_agents))`` where D is the
        sum of the robots' Manhattan distances to their targets.
    :param collision_penalty: subtracted (times the fraction of robots that collided) from the reward.
    """

    name = "coop_nav"
    action_names = ("noop", "up", "down", "right", "left")
    default_max_cycles = 50
    idle_action = 0
    features_are_state = True
    action_meanings = {
        "noop": "stay in the cell",
        "up": "one cell up (+y); off the grid the robot stays",
        "down": "one cell down (-y); off the grid the robot stays",
        "right": "one cell right (+x); off the grid the robot stays",
        "left": "one cell left (-x); off the grid the robot stays",
    }
    reward_summary = ("1 / (1 + D / (distance_scale * n_agents)), D the robots' summed Manhattan distances to "
                      "their targets, less collision_penalty / n_agents per robot that collided (robots that would "
                      "share or swap cells stay), clipped to [0, 1]; 1 only when every robot is home")
    success_summary = "every robot on its own target cell (terminates)"
    version_history = (GameVersion(0, "0.1.0", "the paper's cooperative navigation on a grid (the first release)"),)

    @property
    def feature_units(self) -> tuple[str, ...]:
        """Cells (column or row, row 0 at the bottom), for every feature."""
        return ("cells",) * self.state_dim

    def __init__(self, n_agents: int = 3, grid_size: int = 4, *, distance_scale: float = 1.0,
                 collision_penalty: float = 0.5, slip_prob: float = 0.05, max_cycles: int | None = None) -> None:
        super().__init__(slip_prob=slip_prob, max_cycles=max_cycles)
        self._n = check_positive_int("n_agents", n_agents)
        self.grid_size = check_positive_int("grid_size", grid_size, minimum=2)
        if self.grid_size**2 < self._n:
            raise ValueError(
                f"grid_size={grid_size} has {self.grid_size**2} cells, too few for n_agents={n_agents} robots"
            )
        self.distance_scale = check_positive_float("distance_scale", distance_scale)
        self.collision_penalty = check_probability("collision_penalty", collision_penalty)
        self._agents = tuple(f"robot_{i}" for i in range(self._n))
        self._off_diagonal = ~np.eye(self._n, dtype=bool)
        self._features = tuple(f"{agent}_{f}" for agent in self._agents for f in ("r_x", "r_y", "t_x", "t_y"))

    @property
    def agent_names(self) -> tuple[str, ...]:
        return self._agents

    @property
    def feature_names(self) -> tuple[str, ...]:
        return self._features

    @property
    def state_dim(self) -> int:
        return 4 * self._n

    @property
    def feature_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(self.state_dim), np.full(self.state_dim, self.grid_size - 1.0)

    @property
    def state_resolution(self) -> np.ndarray:
        return np.ones(self.state_dim)  # cells are already discrete

    def sample_initial_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Robots on distinct cells, targets on distinct cells, not every robot already home."""
        cells = self.grid_size**2
        states = np.empty((n, self._n, 4))
        for i in range(n):
            while True:
                robots = rng.choice(cells, size=self._n, replace=False)
                targets = rng.choice(cells, size=self._n, replace=False)
                if np.any(robots != targets):
                    break
            states[i, :, 0], states[i, :, 1] = robots % self.grid_size, robots // self.grid_size
            states[i, :, 2], states[i, :, 3] = targets % self.grid_size, targets // self.grid_size
        return states.reshape(n, self.state_dim)

    def dynamics(self, states: np.ndarray, actions: np.ndarray):
        if _compiled_step is not None:  # the same arithmetic as dynamics_numpy, compiled (tested equal)
            states = np.ascontiguousarray(states, dtype=np.float64)
            out = np.empty_like(states)
            reward = np.empty(states.shape[0])
            success = np.empty(states.shape[0], dtype=np.bool_)
            _compiled_step(states.reshape(-1, 4 * self._n), np.ascontiguousarray(actions, dtype=np.int64), MOVES,
                           float(self.grid_size), self.distance_scale * self._n, self.collision_penalty / self._n,
                           out.reshape(-1, 4 * self._n), reward, success)
            return out, reward, success
        return self.dynamics_numpy(states, actions)

    def dynamics_numpy(self, states: np.ndarray, actions: np.ndarray):
        """The game's rules in numpy: the reference every faster path is tested against."""
        grid = states.reshape(-1, self._n, 4)
        position, target = grid[:, :, :2], grid[:, :, 2:]
        proposed = np.minimum(np.maximum(position + MOVES[actions], 0.0), self.grid_size - 1.0)
        collided = self._resolve_collisions(position, proposed)
        next_grid = np.concatenate([proposed, target], axis=2)
        distance = np.abs(proposed - target).sum(axis=(1, 2))
        reward = 1.0 / (1.0 + distance / (self.distance_scale * self._n))
        if collided is not None:
            reward = np.maximum(reward - (self.collision_penalty / self._n) * collided.sum(axis=1), 0.0)
        return next_grid.reshape(states.shape), reward, distance == 0

    def _resolve_collisions(self, position: np.ndarray, proposed: np.ndarray) -> np.ndarray | None:
        """Send colliding robots back to their cells (in place on ``proposed``), until no two robots
        share a cell or swap; returns which robots collided ``(B, n)``, or None if none did."""
        g = self.grid_size
        old = position[:, :, 0] + g * position[:, :, 1]  # cell indices, (B, n)
        new = proposed[:, :, 0] + g * proposed[:, :, 1]
        off_diagonal = self._off_diagonal
        collided = None
        for _ in range(self._n):  # each round sends at least one robot back for good
            clash = (new[:, :, None] == new[:, None, :]) | (
                (new[:, :, None] == old[:, None, :]) & (old[:, :, None] == new[:, None, :]))
            clash = (clash & off_diagonal).any(axis=2)
            if not clash.any():
                break
            collided = clash if collided is None else collided | clash
            new = np.where(clash, old, new)
            proposed[clash] = position[clash]
        return collided

    def features(self, states: np.ndarray) -> np.ndarray:
        return np.asarray(states, dtype=np.float64).reshape(-1, self.state_dim)

    def agent_view(self, features: np.ndarray, agent: int) -> np.ndarray:
        """Robot ``agent``'s offset to its target ``(t_x - r_x, t_y - r_y)``: all its own actions
        change; through afterstates, moves blocked by a wall or a teammate show as staying put."""
        own = np.asarray(features).reshape(-1, self._n, 4)[:, agent]
        return own[:, 2:] - own[:, :2]

    def compiled_kernel(self) -> GameKernel | None:
        """:meth:`dynamics`, :meth:`features` and :meth:`agent_view` compiled (:data:`KERNEL`), with
        this game's constants; None without numba or where a subclass changes the model."""
        if _compiled_step is None or not model_of(self, CoopNavScenario):
            return None
        return KERNEL._replace(params=CoopNavParams(MOVES, float(self.grid_size), self.distance_scale * self._n,
                                                    self.collision_penalty / self._n))

    def render(self, state: np.ndarray, width: int = 400, height: int = 400) -> np.ndarray:
        g = self.grid_size
        canvas = Canvas(width, height, (0, g), (0, g))
        grid = np.asarray(state).reshape(self._n, 4)
        for i, (rx, ry, tx, ty) in enumerate(grid):
            colour = agent_colour(i)
            light = (255 - (255 - colour.astype(int)) * 0.35).astype(np.uint8)
            canvas.rect(tx + 0.04, ty + 0.04, tx + 0.96, ty + 0.96, light)
        canvas.grid_lines(range(g + 1), range(g + 1), thickness=0.03)
        for i, (rx, ry, tx, ty) in enumerate(grid):
            canvas.circle(rx + 0.5, ry + 0.5, 0.3, agent_colour(i))
        return canvas.image


@njit
def _step_kernel(states, actions, moves, grid_size, scale_n, penalty_n, out, reward, success):
    """:meth:`CoopNavScenario.dynamics_numpy` row by row: clip the moves to the grid, send back the
    robots that share a cell or swap (rounds until none do), reward and success."""
    n = actions.shape[1]
    old = np.empty(n)
    new = np.empty(n)
    px = np.empty(n)
    py = np.empty(n)
    clash = np.empty(n, dtype=np.bool_)
    collided = np.empty(n, dtype=np.bool_)
    top = grid_size - 1.0
    for b in range(states.shape[0]):
        for i in range(n):
            x, y = states[b, 4 * i], states[b, 4 * i + 1]
            px[i] = min(max(x + moves[actions[b, i], 0], 0.0), top)
            py[i] = min(max(y + moves[actions[b, i], 1], 0.0), top)
            old[i] = x + grid_size * y
            new[i] = px[i] + grid_size * py[i]
            collided[i] = False
        any_collision = False
        for _ in range(n):
            found = False
            for i in range(n):
                clash[i] = False
                for j in range(n):
                    if j != i and (new[i] == new[j] or (new[i] == old[j] and old[i] == new[j])):
                        clash[i] = True
                        found = True
                        break
            if not found:
                break
            any_collision = True
            for i in range(n):
                if clash[i]:
                    collided[i] = True
                    new[i] = old[i]
                    px[i] = states[b, 4 * i]
                    py[i] = states[b, 4 * i + 1]
        distance = 0.0
        count = 0
        for i in range(n):
            out[b, 4 * i] = px[i]
            out[b, 4 * i + 1] = py[i]
            out[b, 4 * i + 2] = states[b, 4 * i + 2]
            out[b, 4 * i + 3] = states[b, 4 * i + 3]
            distance += abs(px[i] - states[b, 4 * i + 2]) + abs(py[i] - states[b, 4 * i + 3])
            count += collided[i]
        r = 1.0 / (1.0 + distance / scale_n)
        if any_collision:
            r = max(r - penalty_n * count, 0.0)
        reward[b] = r
        success[b] = distance == 0.0


_compiled_step = _step_kernel if getattr(_step_kernel, "compiled", False) else None


# ---------------------------------------------------------------------------------------- the compiled kernel
class CoopNavParams(NamedTuple):
    """CoopNav's constants as its compiled kernel reads them (:class:`~qcp_envs.kernels.GameKernel`)."""

    moves: np.ndarray
    grid_size: float
    scale_n: float  #: distance_scale * n_agents
    penalty_n: float  #: collision_penalty / n_agents


@njit
def _kernel_step(params, states, actions, out, reward, success):
    _step_kernel(states, actions, params.moves, params.grid_size, params.scale_n, params.penalty_n, out, reward,
                 success)


@njit
def _kernel_view(params, features, agent, out):
    """:meth:`CoopNavScenario.agent_view` of one row: the robot's offset to its target."""
    base = 4 * agent
    out[0] = features[base + 2] - features[base]
    out[1] = features[base + 3] - features[base + 1]


#: the kernel of every CoopNav (:meth:`CoopNavScenario.compiled_kernel` fills in the constants)
KERNEL = GameKernel(CoopNavParams(MOVES, 4.0, 3.0, 0.5 / 3), _kernel_step, state_features, _kernel_view)
if _compiled_step is not None:
    register_kernel(KERNEL)
