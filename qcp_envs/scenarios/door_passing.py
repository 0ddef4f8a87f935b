"""DoorPassing: two robots on opposite sides of a wall swap sides through a door that lets one
robot through at a time (paper Sec. IV-D, "Door Passing").

Positions are continuous; each action moves a robot by a fixed ``step`` (noop, up, down, right,
left). A move that would make a robot's disc overlap the wall, leave the room or overlap the
other robot is blocked (the robot stays). State = features = ``[r_x, r_y, t_x, t_y]`` per robot,
the paper's 8 features.

Starts and targets lie in the lower part of the room and the door in the upper part, so the
straight line to the target runs into the wall: greedily following the distance term leads to
the deadlock the paper describes, and the team must first move away from its targets.
"""

from __future__ import annotations

import numpy as np

from qcp_envs.core import Scenario, check_positive_float
from qcp_envs.rendering import Canvas, agent_colour

MOVES = np.array([[0, 0], [0, 1], [0, -1], [1, 0], [-1, 0]], dtype=np.float64)


class DoorPassingScenario(Scenario):
    """Two robots swap sides through a door.

    :param width, height: room size in metres (the wall stands at ``x = width / 2``).
    :param wall_thickness: thickness of the wall in metres.
    :param door_center, door_width: the door's centre height and width in metres; with the
        default robot radius 0.15 m the 0.5 m door admits one robot at a time.
    :param step: distance a move covers, metres.
    :param robot_radius: robots are discs of this radius.
    :param goal_tolerance: a robot is home within this distance of its target (default: ``step``,
        so a target is always reachable on the lattice of positions a start can reach).
    :param weights: weights of (distance to targets, clearance from the wall, robot separation);
        non-negative, summing to 1.
    :param distance_scale: distance term is ``1 / (1 + max(d - goal_tolerance, 0) / distance_scale)``.
    :param clearance_scale: clearance term is ``min(clearance, clearance_scale) / clearance_scale``;
        the default 0.1 m is the free half-width of the door, so a robot on the door's centre line
        is not penalised while one grazing the wall is.
    :param safe_separation: separation term is ``min(d_robots, safe_separation) / safe_separation``.
    :param start_band: starts and targets are drawn with ``y`` in the lowest ``start_band`` of the room.
    """

    name = "door_passing"
    action_names = ("noop", "up", "down", "right", "left")
    default_max_cycles = 80
    render_size = (480, 320)
    idle_action = 0
    features_are_state = True

    def __init__(self, *, width: float = 3.0, height: float = 2.0, wall_thickness: float = 0.1,
                 door_center: float = 1.6, door_width: float = 0.5, step: float = 0.2,
                 robot_radius: float = 0.15, goal_tolerance: float | None = None,
                 weights: tuple[float, float, float] = (0.7, 0.15, 0.15), distance_scale: float = 0.5,
                 clearance_scale: float = 0.1, safe_separation: float = 0.6, start_band: float = 0.6,
                 slip_prob: float = 0.05, max_cycles: int | None = None) -> None:
        super().__init__(slip_prob=slip_prob, max_cycles=max_cycles)
        self.width = check_positive_float("width", width)
        self.height = check_positive_float("height", height)
        self.wall_thickness = check_positive_float("wall_thickness", wall_thickness)
        self.door_width = check_positive_float("door_width", door_width)
        self.step_size = check_positive_float("step", step)
        self.robot_radius = check_positive_float("robot_radius", robot_radius)
        self.goal_tolerance = check_positive_float("goal_tolerance", step if goal_tolerance is None else goal_tolerance)
        self.distance_scale = check_positive_float("distance_scale", distance_scale)
        self.clearance_scale = check_positive_float("clearance_scale", clearance_scale)
        self.safe_separation = check_positive_float("safe_separation", safe_separation)
        self.door_center = float(door_center)
        self.start_band = float(start_band)
        w = np.asarray(weights, dtype=np.float64)
        if w.shape != (3,) or np.any(~np.isfinite(w)) or np.any(w < 0) or not np.isclose(w.sum(), 1.0):
            raise ValueError(f"weights must be 3 non-negative numbers summing to 1, got {weights!r}")
        self.weights = w
        if not 2 * robot_radius < door_width:
            raise ValueError(f"door_width={door_width} must exceed the robot diameter {2 * robot_radius}")
        if not (0 < door_center - door_width / 2 and door_center + door_width / 2 < height):
            raise ValueError(f"door_center={door_center} puts the door outside the wall of height {height}")
        if not 0 < start_band <= 1:
            raise ValueError(f"start_band must be in (0, 1], got {start_band!r}")
        if width / 2 - wall_thickness / 2 < 4 * robot_radius:
            raise ValueError(f"width={width} leaves no room for a robot beside the wall")
        self.wall_x = (width / 2 - wall_thickness / 2, width / 2 + wall_thickness / 2)
        self._moves = MOVES * self.step_size
        # a disc is inside the room when |centre - room centre| <= room half-size - radius, per axis
        self._room_centre = (width / 2, height / 2)
        self._room_reach = (width / 2 - robot_radius, height / 2 - robot_radius)
        self.door_y = (self.door_center - door_width / 2, self.door_center + door_width / 2)

    agent_names = ("robot_0", "robot_1")
    feature_names = tuple(f"robot_{i}_{f}" for i in range(2) for f in ("r_x", "r_y", "t_x", "t_y"))
    state_dim = 8

    @property
    def feature_bounds(self):
        high = np.tile([self.width, self.height], 4)
        return np.zeros(8), high

    @property
    def state_resolution(self) -> np.ndarray:
        return np.full(8, self.step_size)

    # ---------------------------------------------------------------- geometry
    def _wall_clearance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Distance from points to the wall (both leaves beside the door)."""
        dx = np.maximum(np.maximum(self.wall_x[0] - x, x - self.wall_x[1]), 0.0)
        below = np.maximum(y - self.door_y[0], 0.0)  # lower leaf spans y in [0, door_y[0]]
        above = np.maximum(self.door_y[1] - y, 0.0)  # upper leaf spans y in [door_y[1], height]
        return np.hypot(dx, np.minimum(below, above))

    def sample_initial_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        r, margin = self.robot_radius, self.robot_radius + 0.05
        y_max = max(r + 0.01, self.start_band * self.height - r)
        left = (margin, self.wall_x[0] - margin)
        right = (self.wall_x[1] + margin, self.width - margin)

        def draw(x_range):
            return np.stack([rng.uniform(*x_range, size=n), rng.uniform(margin, y_max, size=n)], axis=1)

        states = np.empty((n, 2, 4))
        states[:, 0, :2], states[:, 0, 2:] = draw(left), draw(right)
        states[:, 1, :2], states[:, 1, 2:] = draw(right), draw(left)
        return states.reshape(n, 8)

    def dynamics(self, states: np.ndarray, actions: np.ndarray):
        s = states.reshape(-1, 2, 4)
        x, y = s[:, :, 0], s[:, :, 1]  # (B, 2) each
        move = self._moves[actions]
        nx, ny = x + move[:, :, 0], y + move[:, :, 1]
        r = self.robot_radius
        clearance = self._wall_clearance(nx, ny)
        free = ((np.abs(nx - self._room_centre[0]) <= self._room_reach[0])
                & (np.abs(ny - self._room_centre[1]) <= self._room_reach[1]) & (clearance >= r))
        if not free.all():
            nx, ny = np.where(free, nx, x), np.where(free, ny, y)
            clearance = self._wall_clearance(nx, ny)
        # robots may not overlap: the ones that moved go back, first both if both moved
        gap = np.hypot(nx[:, 0] - nx[:, 1], ny[:, 0] - ny[:, 1])
        if np.any(gap < 2 * r):
            moved = (nx != x) | (ny != y)
            for _ in range(2):
                back = (gap < 2 * r)[:, None] & moved
                if not back.any():
                    break
                nx, ny = np.where(back, x, nx), np.where(back, y, ny)
                moved &= ~back
                gap = np.hypot(nx[:, 0] - nx[:, 1], ny[:, 0] - ny[:, 1])
            clearance = self._wall_clearance(nx, ny)
        next_s = s.copy()
        next_s[:, :, 0], next_s[:, :, 1] = nx, ny
        reward, success = self._reward(nx, ny, s[:, :, 2], s[:, :, 3], clearance, gap)
        return next_s.reshape(states.shape), reward, success

    def _reward(self, x, y, tx, ty, clearance, gap):
        # two robots: explicit sums of the two columns cost less than numpy reductions
        distance = np.hypot(x - tx, y - ty)  # (B, 2)
        reach = self.distance_scale / (self.distance_scale + np.maximum(distance - self.goal_tolerance, 0.0))
        clear = np.minimum(np.maximum(clearance - self.robot_radius, 0.0), self.clearance_scale)
        w = self.weights
        per_robot = (0.5 * w[0]) * reach + (0.5 * w[1] / self.clearance_scale) * clear
        apart = np.minimum(gap, self.safe_separation)
        reward = per_robot[:, 0] + per_robot[:, 1] + (w[2] / self.safe_separation) * apart
        home = distance <= self.goal_tolerance
        return np.minimum(reward, 1.0), home[:, 0] & home[:, 1]

    def features(self, states: np.ndarray) -> np.ndarray:
        return np.asarray(states, dtype=np.float64).reshape(-1, 8)

    def agent_view(self, features: np.ndarray, agent: int) -> np.ndarray:
        """Robot ``agent``'s offset to its target, its position (where the wall and door are) and
        the other robot's position relative to it: ``(B, 6)``."""
        s = np.asarray(features).reshape(-1, 2, 4)
        own, other = s[:, agent], s[:, 1 - agent]
        return np.concatenate([own[:, 2:] - own[:, :2], own[:, :2], other[:, :2] - own[:, :2]], axis=1)

    def render(self, state: np.ndarray, width: int = 480, height: int = 320) -> np.ndarray:
        canvas = Canvas(width, height, (0, self.width), (0, self.height))
        wall = (60, 60, 60)
        canvas.rect(self.wall_x[0], 0, self.wall_x[1], self.door_y[0], wall)
        canvas.rect(self.wall_x[0], self.door_y[1], self.wall_x[1], self.height, wall)
        s = np.asarray(state).reshape(2, 4)
        for i, (rx, ry, tx, ty) in enumerate(s):
            canvas.ring(tx, ty, self.goal_tolerance, 0.03, agent_colour(i))
        for i, (rx, ry, tx, ty) in enumerate(s):
            canvas.circle(rx, ry, self.robot_radius, agent_colour(i))
        return canvas.image
