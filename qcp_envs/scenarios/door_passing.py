"""DoorPassing: two robots on opposite sides of a wall swap sides through a door that lets one
robot through at a time (paper Sec. IV-D, "Door Passing").

The paper formalises the game "by discretizing the continuous state space": here the room is a
lattice of cells, ``side_columns`` on each side of a one-cell wall whose only opening, the door,
is one cell of its top row. Each action moves a robot one cell (noop, up, down, right, left);
a move into the wall or out of the room is blocked, and robots that would end in the same cell
or swap cells (the door holds one robot) stay where they were. State = features =
``[r_x, r_y, t_x, t_y]`` per robot in cells, the paper's 8 features.

Starts and targets lie below the door, robot 0 left of the wall with its target on the right and
robot 1 the other way round, so the straight line to a target runs into the wall: a team that
greedily follows the distance reward ends pressed against the wall (the paper's deadlock), and
the crossing first moves away from the targets. The reward is the paper's weighted sum of three
components (nearness to the targets, clearance from the wall, separation of the robots), scaled
by ``shaping``, and ``1`` when both robots are home (absorbing success): under the paper's
gamma = 0.8 the crossing is worth more than the deadlock only because of that bonus
(docs/envs.md gives the measurements behind every default).
"""

from __future__ import annotations

import numpy as np

from qcp_envs.core import GameVersion, Scenario
from qcp_envs.checks import check_positive_float, check_positive_int, check_probability
from typing import NamedTuple

from qcp_envs.kernels import GameKernel, model_of, njit, register_kernel, state_features
from qcp_envs.rendering import Canvas, agent_colour

MOVES = np.array([[0, 0], [0, 1], [0, -1], [1, 0], [-1, 0]], dtype=np.int64)


class DoorPassingScenario(Scenario):
    """Two robots swap sides through a one-cell door.

    :param side_columns: columns of cells on each side of the wall (the room is
        ``2 * side_columns + 1`` columns wide; the wall is the middle column).
    :param rows: rows of cells; the door is the wall's cell in the top row.
    :param start_rows: starts and targets are drawn in the lowest ``start_rows`` rows (below the
        door, so that the team must move away from its targets to cross). Default 1: every start is
        the paper's case "the door is far from the robot" (docs/envs.md measures the alternatives);
        ``None``: every row below the door's.
    :param weights: weights of (nearness to the targets, clearance from the wall, robot
        separation); non-negative, summing to 1.
    :param shaping: the weighted sum is scaled by this factor, in (0, 1); success pays 1.
    :param distance_scale: a robot's nearness is ``1 / (1 + d / distance_scale)``, ``d`` its
        Manhattan distance to its target in cells.
    :param clearance_scale: a robot's clearance is ``min(c - 1, clearance_scale) / clearance_scale``
        with ``c`` the distance (cells) from its cell to the nearest wall cell: 0 beside the wall.
    :param safe_separation: separation is ``min(d_robots, safe_separation) / safe_separation``
        with ``d_robots`` the robots' Manhattan distance in cells.
    """

    name = "door_passing"
    action_names = ("noop", "up", "down", "right", "left")
    default_max_cycles = 40
    idle_action = 0
    features_are_state = True
    action_meanings = {
        "noop": "stay in the cell",
        "up": "one cell up (+y); into the wall or out of the room the robot stays",
        "down": "one cell down (-y); into the wall or out of the room the robot stays",
        "right": "one cell right (+x); into the wall or out of the room the robot stays",
        "left": "one cell left (-x); into the wall or out of the room the robot stays",
    }
    feature_units = ("cells",) * 8
    reward_summary = ("shaping * (w_near nearness to the targets + w_clear clearance from the wall + w_apart "
                      "separation of the robots), weights=(0.8, 0.1, 0.1), below 1; 1 when both robots are home")
    success_summary = "both robots on their targets across the wall (terminates; the reward of 1 is absorbing)"
    version_history = (
        GameVersion(0, "0.1.0", "a continuous room: under the paper's gamma = 0.8 the deadlock at the wall was "
                                "worth more than crossing, so no team crossed"),
        GameVersion(1, "0.2.0", "a lattice of cells with a success bonus, so that crossing is optimal (the "
                                "paper's door result is a property of the game); the starts and targets lie on the "
                                "bottom row, two rows below the door (start_rows=1, the paper's 'door far from "
                                "the robot')"),
    )
    agent_names = ("robot_0", "robot_1")
    feature_names = tuple(f"robot_{i}_{f}" for i in range(2) for f in ("r_x", "r_y", "t_x", "t_y"))
    state_dim = 8

    def __init__(self, *, side_columns: int = 3, rows: int = 3, start_rows: int | None = 1,
                 weights: tuple[float, float, float] = (0.8, 0.1, 0.1), shaping: float = 0.4,
                 distance_scale: float = 1.0, clearance_scale: float = 1.0, safe_separation: float = 3.0,
                 slip_prob: float = 0.05, max_cycles: int | None = None) -> None:
        super().__init__(slip_prob=slip_prob, max_cycles=max_cycles)
        self.side_columns = check_positive_int("side_columns", side_columns, minimum=2)
        self.rows = check_positive_int("rows", rows, minimum=2)
        self.start_rows = check_positive_int("start_rows", rows - 1 if start_rows is None else start_rows)
        if self.start_rows >= self.rows:
            raise ValueError(f"start_rows={start_rows} must be below the door's row: at most rows - 1 = {rows - 1}")
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (3,) or np.any(~np.isfinite(w)) or np.any(w < 0) or not np.isclose(w.sum(), 1.0):
            raise ValueError(f"weights must be 3 non-negative numbers summing to 1, got {weights!r}")
        self.weights = w
        self.shaping = check_probability("shaping", shaping)
        if not 0.0 < self.shaping < 1.0:
            raise ValueError(f"shaping must lie in (0, 1) so that success pays most, got {shaping!r}")
        self.distance_scale = check_positive_float("distance_scale", distance_scale)
        self.clearance_scale = check_positive_float("clearance_scale", clearance_scale)
        self.safe_separation = check_positive_float("safe_separation", safe_separation)
        self.columns = 2 * self.side_columns + 1
        self.wall_column = self.side_columns
        self.door_row = self.rows - 1
        # free[x, y]: the cells a robot may occupy (everything but the wall's cells below the door)
        self.free = np.ones((self.columns, self.rows), dtype=np.bool_)
        self.free[self.wall_column, : self.door_row] = False
        walls = np.argwhere(~self.free).astype(np.float64)
        cells = np.stack(np.meshgrid(np.arange(self.columns), np.arange(self.rows), indexing="ij"), axis=-1)
        nearest = np.sqrt(((cells[:, :, None, :] - walls[None, None]) ** 2).sum(-1)).min(axis=2)
        #: each cell's clearance term, (columns, rows)
        self.clearance = np.minimum(np.maximum(nearest - 1.0, 0.0), self.clearance_scale) / self.clearance_scale

    @property
    def render_size(self) -> tuple[int, int]:
        """Square cells of 80 pixels."""
        return (80 * self.columns, 80 * self.rows)

    @property
    def feature_bounds(self):
        high = np.tile([self.columns - 1.0, self.rows - 1.0], 4)
        return np.zeros(8), high

    @property
    def state_resolution(self) -> np.ndarray:
        return np.ones(8)  # cells are already discrete

    def sample_initial_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Robot 0 and robot 1's target on a left cell, robot 1 and robot 0's target on a right
        cell, all in the lowest ``start_rows`` rows."""
        def draw(offset):
            return np.stack([offset + rng.integers(0, self.side_columns, size=n),
                             rng.integers(0, self.start_rows, size=n)], axis=1).astype(np.float64)

        right = self.wall_column + 1
        states = np.empty((n, 2, 4))
        states[:, 0, :2], states[:, 0, 2:] = draw(0), draw(right)
        states[:, 1, :2], states[:, 1, 2:] = draw(right), draw(0)
        return states.reshape(n, 8)

    def _constants(self):
        w = self.weights * self.shaping
        return (w[0], w[1], w[2], self.distance_scale, self.safe_separation)

    def dynamics(self, states: np.ndarray, actions: np.ndarray):
        if _compiled_step is not None:  # the same arithmetic as dynamics_numpy, compiled (tested equal)
            states = np.ascontiguousarray(states, dtype=np.float64)
            out = np.empty_like(states)
            reward = np.empty(states.shape[0])
            success = np.empty(states.shape[0], dtype=np.bool_)
            _compiled_step(states.reshape(-1, 8), np.ascontiguousarray(actions, dtype=np.int64), MOVES, self.free,
                           self.clearance, *self._constants(), out.reshape(-1, 8), reward, success)
            return out, reward, success
        return self.dynamics_numpy(states, actions)

    def dynamics_numpy(self, states: np.ndarray, actions: np.ndarray):
        """The game's rules in numpy: the reference every faster path is tested against."""
        s = np.asarray(states, dtype=np.float64).reshape(-1, 2, 4)
        old = s[:, :, :2].astype(np.int64)  # (B, 2, 2) cells
        new = old + MOVES[actions]
        inside = (new[..., 0] >= 0) & (new[..., 0] < self.columns) & (new[..., 1] >= 0) & (new[..., 1] < self.rows)
        ok = inside.copy()
        ok[inside] = self.free[new[..., 0][inside], new[..., 1][inside]]
        new = np.where(ok[..., None], new, old)
        # robots that would share a cell or swap cells stay where they were: the one that moved goes
        # back, and with two robots that leaves both on their own (distinct) cells, so one round is all
        same = np.all(new[:, 0] == new[:, 1], axis=1)
        swap = np.all(new[:, 0] == old[:, 1], axis=1) & np.all(new[:, 1] == old[:, 0], axis=1)
        new = np.where((same | swap)[:, None, None], old, new)
        next_s = s.copy()
        next_s[:, :, :2] = new
        target = s[:, :, 2:]
        distance = np.abs(new - target).sum(axis=2)  # (B, 2) Manhattan, cells
        w_near, w_clear, w_apart, d_scale, sep = self._constants()
        near = d_scale / (d_scale + distance)
        clear = self.clearance[new[..., 0], new[..., 1]]
        apart = np.minimum(np.abs(new[:, 0] - new[:, 1]).sum(axis=1), sep) / sep
        reward = (0.5 * w_near) * (near[:, 0] + near[:, 1]) + (0.5 * w_clear) * (clear[:, 0] + clear[:, 1]) \
            + w_apart * apart
        success = (distance[:, 0] == 0) & (distance[:, 1] == 0)
        return next_s.reshape(np.shape(states)), np.where(success, 1.0, reward), success

    def features(self, states: np.ndarray) -> np.ndarray:
        return np.asarray(states, dtype=np.float64).reshape(-1, 8)

    def agent_view(self, features: np.ndarray, agent: int) -> np.ndarray:
        """Robot ``agent``'s offset to its target, its cell (where the wall and door are) and the
        other robot's cell relative to it: ``(B, 6)``."""
        s = np.asarray(features).reshape(-1, 2, 4)
        own, other = s[:, agent], s[:, 1 - agent]
        return np.concatenate([own[:, 2:] - own[:, :2], own[:, :2], other[:, :2] - own[:, :2]], axis=1)

    def compiled_kernel(self) -> GameKernel | None:
        """:meth:`dynamics`, :meth:`features` and :meth:`agent_view` compiled (:data:`KERNEL`), with
        this game's layout and constants; None without numba or where a subclass changes the model."""
        if _compiled_step is None or not model_of(self, DoorPassingScenario):
            return None
        w_near, w_clear, w_apart, d_scale, sep = (float(c) for c in self._constants())
        return KERNEL._replace(params=DoorPassingParams(MOVES, np.ascontiguousarray(self.free),
                                                        np.ascontiguousarray(self.clearance, dtype=np.float64),
                                                        w_near, w_clear, w_apart, d_scale, sep))

    def render(self, state: np.ndarray, width: int | None = None, height: int | None = None) -> np.ndarray:
        if width is None or height is None:
            width, height = self.render_size
        canvas = Canvas(width, height, (0, self.columns), (0, self.rows))
        for x, y in np.argwhere(~self.free):
            canvas.rect(x, y, x + 1, y + 1, (60, 60, 60))
        s = np.asarray(state).reshape(2, 4)
        for i, (rx, ry, tx, ty) in enumerate(s):
            colour = agent_colour(i)
            light = (255 - (255 - colour.astype(int)) * 0.35).astype(np.uint8)
            canvas.rect(tx + 0.06, ty + 0.06, tx + 0.94, ty + 0.94, light)
        canvas.grid_lines(range(self.columns + 1), range(self.rows + 1), thickness=0.03)
        for i, (rx, ry, tx, ty) in enumerate(s):
            canvas.circle(rx + 0.5, ry + 0.5, 0.3, agent_colour(i))
        return canvas.image


@njit
def _step_kernel(states, actions, moves, free, clearance, w_near, w_clear, w_apart, d_scale, sep, out, reward,
                 success):
    """:meth:`DoorPassingScenario.dynamics_numpy` row by row."""
    columns, rows = free.shape
    for b in range(states.shape[0]):
        ox0, oy0 = int(states[b, 0]), int(states[b, 1])
        ox1, oy1 = int(states[b, 4]), int(states[b, 5])
        nx0, ny0 = ox0 + moves[actions[b, 0], 0], oy0 + moves[actions[b, 0], 1]
        nx1, ny1 = ox1 + moves[actions[b, 1], 0], oy1 + moves[actions[b, 1], 1]
        if not (0 <= nx0 < columns and 0 <= ny0 < rows and free[nx0, ny0]):
            nx0, ny0 = ox0, oy0
        if not (0 <= nx1 < columns and 0 <= ny1 < rows and free[nx1, ny1]):
            nx1, ny1 = ox1, oy1
        if (nx0 == nx1 and ny0 == ny1) or (nx0 == ox1 and ny0 == oy1 and nx1 == ox0 and ny1 == oy0):
            nx0, ny0, nx1, ny1 = ox0, oy0, ox1, oy1  # a clash: both stay (see dynamics_numpy)
        for k in range(8):
            out[b, k] = states[b, k]
        out[b, 0], out[b, 1], out[b, 4], out[b, 5] = nx0, ny0, nx1, ny1
        d0 = abs(nx0 - states[b, 2]) + abs(ny0 - states[b, 3])
        d1 = abs(nx1 - states[b, 6]) + abs(ny1 - states[b, 7])
        apart = min(abs(nx0 - nx1) + abs(ny0 - ny1), sep) / sep
        r = (0.5 * w_near) * (d_scale / (d_scale + d0) + d_scale / (d_scale + d1)) \
            + (0.5 * w_clear) * (clearance[nx0, ny0] + clearance[nx1, ny1]) + w_apart * apart
        success[b] = d0 == 0.0 and d1 == 0.0
        reward[b] = 1.0 if success[b] else r


_compiled_step = _step_kernel if getattr(_step_kernel, "compiled", False) else None


# ---------------------------------------------------------------------------------------- the compiled kernel
class DoorPassingParams(NamedTuple):
    """DoorPassing's layout and constants as its compiled kernel reads them."""

    moves: np.ndarray
    free: np.ndarray
    clearance: np.ndarray
    w_near: float
    w_clear: float
    w_apart: float
    d_scale: float
    sep: float


@njit
def _kernel_step(params, states, actions, out, reward, success):
    _step_kernel(states, actions, params.moves, params.free, params.clearance, params.w_near, params.w_clear,
                 params.w_apart, params.d_scale, params.sep, out, reward, success)


@njit
def _kernel_view(params, features, agent, out):
    """:meth:`DoorPassingScenario.agent_view` of one row."""
    base = 4 * agent
    other = 4 * (1 - agent)
    out[0] = features[base + 2] - features[base]
    out[1] = features[base + 3] - features[base + 1]
    out[2] = features[base]
    out[3] = features[base + 1]
    out[4] = features[other] - features[base]
    out[5] = features[other + 1] - features[base + 1]


#: the kernel of every DoorPassing (:meth:`DoorPassingScenario.compiled_kernel` fills in the constants)
KERNEL = GameKernel(DoorPassingParams(MOVES, np.ones((1, 1), dtype=np.bool_), np.zeros((1, 1)), 1.0, 1.0, 1.0, 1.0,
                                      1.0), _kernel_step, state_features, _kernel_view)
if _compiled_step is not None:
    register_kernel(KERNEL)
