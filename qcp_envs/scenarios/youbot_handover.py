"""YoubotHandover: two KUKA youBots bring their grippers together for a hand-over at a 1 m base
distance (paper Sec. IV-C, "Hand-over").

The robots are described by our own URDF of primitive shapes (``qcp_envs/assets/youbot.urdf``,
published youBot dimensions). The planning model is written in numpy and batched (the reference;
``dynamics`` and ``features`` run it compiled, see :mod:`qcp_envs.scenarios._youbot_kernel`):

* **state** (16 float64): per robot ``[x, y, yaw, q1, q2, q3, q4, q5]`` (base pose on the floor in
  the world frame, arm joint angles in rad), robot_0 first. ``yaw`` never changes (there is no
  rotation action); ``q5`` (wrist roll) never changes either (it does not move the grasp point).
* **features** (the paper's 5): robot_1 base minus robot_0 base (x, y) and robot_1 grasp point
  minus robot_0 grasp point (x, y, z), world frame, metres.
* **actions** (10 per robot): six Cartesian grasp-point steps of ``ee_step`` in the robot's base
  frame (up, down, forward, backward, right, left), solved by exact analytic inverse kinematics
  that keeps all joints inside their limits, and four omnidirectional base translations of
  ``base_step`` in the base frame (forward, backward, left, right).
* **collisions** (numpy, no physics engine in the hot path): chassis against chassis (oriented
  rectangles, separating axes), arm points against the floor, against the robot's own chassis and
  arm column, and against the other robot's chassis and arm column. A move that would collide is
  blocked (the robot stays).
* **reward** ``w_base / (1 + |d_base - d*| / base_scale) + w_ee / (1 + d_ee / ee_scale)`` in [0, 1].
* **success** (terminal): grasp points within ``handover_distance`` and, unless
  ``success_base_tolerance`` is None, base distance within that tolerance of ``d*``.

PyBullet is used for rendering and for verifying the numpy model (forward kinematics, collision
verdicts); its DIRECT client is created lazily and released by :meth:`close`. See
``docs/envs.md`` for the full card.
"""

from __future__ import annotations

import functools
import math
import warnings
import weakref
from importlib import resources
from typing import Sequence

import numpy as np

from qcp_envs.core import GameVersion, Scenario
from qcp_envs.checks import check_positive_float, check_positive_int, check_probability, check_range
from qcp_envs.scenarios._youbot_geometry import (  # noqa: F401  (the scenario's public constants)
    CHASSIS_HALF_X, CHASSIS_HALF_Y, CHASSIS_BOTTOM, CHASSIS_TOP, WHEEL_RADIUS, MOUNT_X, MOUNT_Z, D1, A1, A2,
    A3, D5, WRIST_TO_J5, COLUMN_RADIUS, COLUMN_TOP, ARM_RADIUS, MIN_ARM_HEIGHT, FINGER_OPENING, JOINT_LOWER,
    JOINT_UPPER, JOINT_NAMES, KINEMATIC_POINTS, KINEMATIC_LINKS, ROBOT_DIM, N_ROBOTS, ACTION_NAMES,
    N_ARM_ACTIONS, ARM_DIRECTIONS, BASE_DIRECTIONS, PITCH_OFFSETS, DLS_DAMPING, ROBOT_COLOURS,
)


def _wrap(angle: np.ndarray) -> np.ndarray:
    """Angles into [-pi, pi)."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def arm_points_base(q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Forward kinematics of arms in their base frames.

    :param q: ``(N, >=4)`` joint angles (q5 is not needed: it rolls about the last link).
    :return: ``(x, y, z)``, each ``(N, 5)``: joint 2, joint 3 (elbow), joint 4 (wrist), joint 5
        and the grasp point (:data:`KINEMATIC_POINTS`).
    """
    q2 = q[:, 1]
    t3 = q2 + q[:, 2]
    t4 = t3 + q[:, 3]
    s4, c4 = np.sin(t4), np.cos(t4)
    # (r, h): signed radial distance from the joint-1 axis in the arm plane, height above the mount
    r = np.empty((q.shape[0], 5))
    h = np.empty((q.shape[0], 5))
    r[:, 0] = A1
    h[:, 0] = D1
    r[:, 1] = A1 + A2 * np.sin(q2)
    h[:, 1] = D1 + A2 * np.cos(q2)
    r[:, 2] = r[:, 1] + A3 * np.sin(t3)
    h[:, 2] = h[:, 1] + A3 * np.cos(t3)
    r[:, 3] = r[:, 2] + WRIST_TO_J5 * s4
    h[:, 3] = h[:, 2] + WRIST_TO_J5 * c4
    r[:, 4] = r[:, 2] + D5 * s4
    h[:, 4] = h[:, 2] + D5 * c4
    c1, s1 = np.cos(q[:, 0:1]), np.sin(q[:, 0:1])
    return MOUNT_X + r * c1, r * s1, MOUNT_Z + h


def ee_base(q: np.ndarray) -> np.ndarray:
    """Grasp points of arms in their base frames: ``(N, >=4)`` joints -> ``(N, 3)``."""
    q2 = q[:, 1]
    t3 = q2 + q[:, 2]
    t4 = t3 + q[:, 3]
    r = A1 + A2 * np.sin(q2) + A3 * np.sin(t3) + D5 * np.sin(t4)
    out = np.empty((q.shape[0], 3))
    out[:, 0] = MOUNT_X + r * np.cos(q[:, 0])
    out[:, 1] = r * np.sin(q[:, 0])
    out[:, 2] = MOUNT_Z + D1 + A2 * np.cos(q2) + A3 * np.cos(t3) + D5 * np.cos(t4)
    return out


def _to_world(base: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Base-frame planar coordinates ``(N, P)`` to world, for bases ``(N, >=3)`` = (x, y, yaw, ...)."""
    c, s = np.cos(base[:, 2:3]), np.sin(base[:, 2:3])
    return base[:, 0:1] + c * x - s * y, base[:, 1:2] + s * x + c * y


def _self_collision(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Arm points in the base frame (each ``(..., 5)``, :data:`KINEMATIC_POINTS`) -> ``(...)`` bool.

    Collides when the elbow, wrist, joint 5 or grasp point is below :data:`MIN_ARM_HEIGHT` or
    inside the robot's own chassis grown by :data:`ARM_RADIUS`, or when the wrist, joint 5 or grasp
    point is inside its own arm column (below the joint-2 housing)."""
    x, y, z = x[..., 1:], y[..., 1:], z[..., 1:]
    hit = (z < MIN_ARM_HEIGHT) | (
        (z < CHASSIS_TOP + ARM_RADIUS)
        & (np.abs(x) < CHASSIS_HALF_X + ARM_RADIUS)
        & (np.abs(y) < CHASSIS_HALF_Y + ARM_RADIUS)
    )
    dx, dy = x[..., 1:] - MOUNT_X, y[..., 1:]
    column = (z[..., 1:] < CHASSIS_TOP + D1 - 0.04) & (dx * dx + dy * dy < (COLUMN_RADIUS + ARM_RADIUS) ** 2)
    return hit.any(axis=-1) | column.any(axis=-1)


def base_separation(base0: np.ndarray, base1: np.ndarray) -> np.ndarray:
    """Separating-axis gap of the two chassis rectangles (the boxes have the same height).

    :param base0, base1: ``(N, >=3)`` (x, y, yaw, ...).
    :return: ``(N,)``: the largest gap over the four edge normals; negative iff the rectangles
        overlap (positive values are a lower bound on their distance).
    """
    dx, dy = base1[:, 0] - base0[:, 0], base1[:, 1] - base0[:, 1]
    c0, s0 = np.cos(base0[:, 2]), np.sin(base0[:, 2])
    c1, s1 = np.cos(base1[:, 2]), np.sin(base1[:, 2])
    cd = np.abs(c0 * c1 + s0 * s1)  # |cos(yaw1 - yaw0)|
    sd = np.abs(s1 * c0 - c1 * s0)  # |sin(yaw1 - yaw0)|
    hx, hy = CHASSIS_HALF_X, CHASSIS_HALF_Y
    rx = hx + hx * cd + hy * sd  # both radii along a length axis
    ry = hy + hx * sd + hy * cd  # both radii along a width axis
    gap = np.abs(dx * c0 + dy * s0) - rx
    gap = np.maximum(gap, np.abs(-dx * s0 + dy * c0) - ry)
    gap = np.maximum(gap, np.abs(dx * c1 + dy * s1) - rx)
    return np.maximum(gap, np.abs(-dx * s1 + dy * c1) - ry)


def bases_overlap_np(base0: np.ndarray, base1: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: the two chassis boxes overlap (see :func:`base_separation`)."""
    return base_separation(base0, base1) < 0.0


def _arm_hits_other(wx: np.ndarray, wy: np.ndarray, z: np.ndarray, other: np.ndarray) -> np.ndarray:
    """Arm points (world, each ``(N, 5)``) of one robot inside the other robot's chassis or arm
    column, both grown by :data:`ARM_RADIUS`. ``other``: ``(N, >=3)`` base pose -> ``(N,)`` bool."""
    c, s = np.cos(other[:, 2:3]), np.sin(other[:, 2:3])
    dx, dy = wx - other[:, 0:1], wy - other[:, 1:2]
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    chassis = (z < CHASSIS_TOP + ARM_RADIUS) & (np.abs(lx) < CHASSIS_HALF_X + ARM_RADIUS) & (
        np.abs(ly) < CHASSIS_HALF_Y + ARM_RADIUS)
    mx = lx - MOUNT_X
    column = (z < COLUMN_TOP + ARM_RADIUS) & (mx * mx + ly * ly < (COLUMN_RADIUS + ARM_RADIUS) ** 2)
    return (chassis | column).any(axis=-1)


def _pair_collision(base0, pts0, base1, pts1) -> np.ndarray:
    """Inter-robot collision of two configurations; ``pts`` are world ``(x, y, z)`` arm points."""
    return bases_overlap_np(base0, base1) | _arm_hits_other(*pts0, base1) | _arm_hits_other(*pts1, base0)


@functools.cache
def _compiled():
    """The compiled loops (:mod:`qcp_envs.scenarios._youbot_kernel`, built with
    :func:`qcp_envs.kernels.njit` as every game's kernel), or None (with a warning, once) when
    numba is not installed and the numpy model runs instead."""
    from qcp_envs.scenarios import _youbot_kernel

    if not _youbot_kernel.dynamics.compiled:
        warnings.warn("YoubotHandover runs its numpy model: install numba for the compiled one (pip install numba)",
                      RuntimeWarning, stacklevel=3)
        return None
    return _youbot_kernel


def _disconnect(client_id: list[int | None]) -> None:
    """Finaliser shared by :meth:`close` and garbage collection: disconnect the pybullet client."""
    if client_id[0] is not None:
        import pybullet as p

        try:
            p.disconnect(physicsClientId=client_id[0])
        except Exception:  # pragma: no cover - already gone (e.g. at interpreter exit)
            pass
        client_id[0] = None


class YoubotHandoverScenario(Scenario):
    """Two youBots facing each other must bring their grippers together at a 1 m base distance.

    :param base_step: base translation per base action (m).
    :param ee_step: grasp-point displacement per arm action (m).
    :param base_weight: weight of the base-distance reward component (``base_weight + ee_weight = 1``).
    :param ee_weight: weight of the grasp-point-distance reward component.
    :param desired_base_distance: the base centre distance the reward asks for (paper: 1.0 m).
    :param base_scale: the base component is ``1 / (1 + |d_base - desired| / base_scale)`` (m).
    :param ee_scale: the grasp-point component is ``1 / (1 + d_ee / ee_scale)`` (m).
    :param handover_distance: grasp points closer than this allow the hand-over (success, m).
    :param success_base_tolerance: success also needs ``|d_base - desired| <= tolerance`` (m);
        ``None`` drops that requirement.
    :param max_joint_step: an arm action whose IK solution moves any joint by more than this (rad,
        < pi/2) is infeasible (no jumps between IK branches through unchecked configurations).
    :param arena_half_size: base centres stay in ``[-a, a]^2`` (m); moves out are blocked.
    :param initial_distance: range of the initial base-centre distance (m).
    :param initial_lateral: the initial lateral offset of robot_1 is uniform in +-this (m).
    :param initial_yaw: each robot's heading is perturbed uniformly in +-this (rad, <= 30 deg)
        from facing the other robot.
    :param slip_prob: probability that an agent's action is replaced by a uniformly drawn one.
    :param max_cycles: episode length after which the shells truncate.
    """

    name = "youbot_handover"
    action_names = ACTION_NAMES
    default_max_cycles = 100
    action_meanings = {
        **{f"arm-{d}": f"moves the grasp point ee_step (0.03 m) {d} ({axis}, the robot's base frame); without a "
                       "feasible, collision-free IK step the arm stays"
           for d, axis in (("up", "+z"), ("down", "-z"), ("forward", "+x"), ("backward", "-x"), ("right", "-y"),
                           ("left", "+y"))},
        **{f"base-{d}": f"moves the base base_step (0.05 m) {d} ({axis}, its own frame); out of the arena or into a "
                        "collision the robot stays"
           for d, axis in (("forward", "+x"), ("backward", "-x"), ("left", "+y"), ("right", "-y"))},
    }
    feature_units = ("m",) * 5
    reward_summary = ("base_weight / (1 + |d_base - desired_base_distance| / base_scale) + ee_weight / (1 + d_ee / "
                      "ee_scale): d_base the distance of the base centres, d_ee of the grasp points (m); 1 only at "
                      "1 m with touching grasp points")
    success_summary = ("grasp points within handover_distance (0.05 m) and bases within success_base_tolerance "
                       "(0.1 m) of desired_base_distance (terminates)")
    version_history = (GameVersion(0, "0.1.0", "the paper's hand-over of two youBots (the first release)"),)

    def __init__(
        self,
        *,
        base_step: float = 0.05,
        ee_step: float = 0.03,
        base_weight: float = 0.5,
        ee_weight: float = 0.5,
        desired_base_distance: float = 1.0,
        base_scale: float = 0.1,
        ee_scale: float = 0.1,
        handover_distance: float = 0.05,
        success_base_tolerance: float | None = 0.1,
        max_joint_step: float = 0.5,
        arena_half_size: float = 2.0,
        initial_distance: Sequence[float] = (1.3, 1.8),
        initial_lateral: float = 0.25,
        initial_yaw: float = math.radians(15.0),
        slip_prob: float = 0.05,
        max_cycles: int | None = None,
    ) -> None:
        super().__init__(slip_prob=slip_prob, max_cycles=max_cycles)
        self.base_step = check_positive_float("base_step", base_step)
        self.ee_step = check_positive_float("ee_step", ee_step)
        self.base_weight = check_probability("base_weight", base_weight)
        self.ee_weight = check_probability("ee_weight", ee_weight)
        if abs(self.base_weight + self.ee_weight - 1.0) > 1e-9:
            raise ValueError(
                f"base_weight + ee_weight must be 1 (the reward is in [0, 1]), got "
                f"base_weight={base_weight!r} and ee_weight={ee_weight!r}"
            )
        self.desired_base_distance = check_positive_float("desired_base_distance", desired_base_distance)
        self.base_scale = check_positive_float("base_scale", base_scale)
        self.ee_scale = check_positive_float("ee_scale", ee_scale)
        self.handover_distance = check_positive_float("handover_distance", handover_distance)
        self.success_base_tolerance = (
            None if success_base_tolerance is None
            else check_positive_float("success_base_tolerance", success_base_tolerance)
        )
        self.max_joint_step = check_positive_float("max_joint_step", max_joint_step)
        if self.max_joint_step >= math.pi / 2:
            raise ValueError(f"max_joint_step must be below pi/2 rad, got {max_joint_step!r}")
        self.arena_half_size = check_positive_float("arena_half_size", arena_half_size)
        min_distance = 2 * CHASSIS_HALF_X + 1e-3  # facing robots must not start in collision
        self.initial_distance = check_range("initial_distance", initial_distance, min_distance)
        self.initial_lateral = check_positive_float("initial_lateral", initial_lateral, allow_zero=True)
        self.initial_yaw = check_positive_float("initial_yaw", initial_yaw, allow_zero=True)
        if self.initial_yaw > math.radians(30.0) + 1e-12:
            raise ValueError(f"initial_yaw must be at most 30 degrees (0.5236 rad), got {initial_yaw!r}")
        if self.initial_distance[1] / 2 + self.initial_lateral / 2 >= self.arena_half_size:
            raise ValueError(
                f"arena_half_size={arena_half_size!r} is too small for initial_distance={initial_distance!r} "
                f"and initial_lateral={initial_lateral!r}"
            )
        self._arm_dirs = ARM_DIRECTIONS * self.ee_step
        self._base_dirs = BASE_DIRECTIONS * self.base_step
        reach = MOUNT_X + A1 + A2 + A3 + D5
        rel_base = 2 * self.arena_half_size
        self._feature_high = np.array([rel_base, rel_base, rel_base + 2 * reach, rel_base + 2 * reach,
                                       MOUNT_Z + D1 + A2 + A3 + D5])
        # pybullet (rendering and verification only), created lazily
        self._client: list[int | None] = [None]
        self._finalizer = weakref.finalize(self, _disconnect, self._client)
        self._bodies: tuple[int, int] | None = None
        self._ball: int | None = None
        self._joint_index: dict[str, int] = {}
        self._base_inertial_offset: list[float] = [0.0, 0.0, 0.0]

    # ------------------------------------------------------------------ spaces
    @property
    def agent_names(self) -> tuple[str, ...]:
        return ("robot_0", "robot_1")

    @property
    def feature_names(self) -> tuple[str, ...]:
        return ("rel_base_x", "rel_base_y", "rel_ee_x", "rel_ee_y", "rel_ee_z")

    @property
    def state_dim(self) -> int:
        return N_ROBOTS * ROBOT_DIM

    @property
    def feature_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return -self._feature_high, self._feature_high.copy()

    @property
    def state_resolution(self) -> np.ndarray:
        """Half a step: one base action changes the relative base position by ``base_step``, one
        arm action the relative grasp point by ``ee_step``, so every executed move changes the key
        (on the axis where it moves at least step / sqrt(3) > xi)."""
        return np.array([self.base_step / 2] * 2 + [self.ee_step / 2] * 3)

    # ------------------------------------------------------------------ kinematics helpers
    @staticmethod
    def _robots(states: np.ndarray) -> np.ndarray:
        """``(B * 2, 8)`` rows, row ``2 b + i`` is robot ``i`` of state ``b``."""
        return np.asarray(states, dtype=np.float64).reshape(-1, ROBOT_DIM)

    def kinematic_points(self, states: np.ndarray) -> np.ndarray:
        """World positions of :data:`KINEMATIC_POINTS` of both arms, ``(B, 2, 5, 3)``."""
        flat = self._robots(states)
        x, y, z = arm_points_base(flat[:, 3:])
        wx, wy = _to_world(flat, x, y)
        return np.stack([wx, wy, z], axis=-1).reshape(-1, N_ROBOTS, 5, 3)

    def ee_positions(self, states: np.ndarray) -> np.ndarray:
        """World grasp points of both robots, ``(B, 2, 3)``."""
        flat = self._robots(states)
        ee = ee_base(flat[:, 3:])
        wx, wy = _to_world(flat, ee[:, 0:1], ee[:, 1:2])
        ee[:, 0], ee[:, 1] = wx[:, 0], wy[:, 0]
        return ee.reshape(-1, N_ROBOTS, 3)

    def in_collision(self, states: np.ndarray) -> np.ndarray:
        """``(B,)`` bool: the numpy collision verdict (what :meth:`dynamics` never moves into)."""
        flat = self._robots(states)
        x, y, z = arm_points_base(flat[:, 3:])
        self_hit = _self_collision(x, y, z).reshape(-1, N_ROBOTS).any(axis=1)
        wx, wy = _to_world(flat, x, y)
        pts0 = (wx[0::2], wy[0::2], z[0::2])
        pts1 = (wx[1::2], wy[1::2], z[1::2])
        return self_hit | _pair_collision(flat[0::2], pts0, flat[1::2], pts1)

    def bases_overlap(self, states: np.ndarray) -> np.ndarray:
        """``(B,)`` bool: the two chassis boxes overlap."""
        flat = self._robots(states)
        return bases_overlap_np(flat[0::2], flat[1::2])

    def joint_limits_ok(self, states: np.ndarray) -> np.ndarray:
        """``(B,)`` bool: every arm joint inside its URDF limits."""
        q = self._robots(states)[:, 3:].reshape(-1, N_ROBOTS, 5)
        return ((q >= JOINT_LOWER - 1e-12) & (q <= JOINT_UPPER + 1e-12)).all(axis=(1, 2))

    def solve_arm_step(self, q: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Analytic IK for grasp-point targets in the base frame, closest feasible solution.

        ``q1`` points the arm plane at the target (on the side of the current plane, so that it
        moves by less than pi/2; the other side is out of reach of ``max_joint_step``). For a set
        of last-link pitches (the damped-least-squares prediction of the minimal joint step, the
        pitch held, and fixed offsets) and both elbow branches, the planar 3-link chain is solved
        exactly. Among the candidates inside the joint limits, moving no joint by more than
        ``max_joint_step`` and free of floor / own-chassis / own-column collisions, the one
        closest to ``q`` (Euclidean, rad) is returned.

        :param q: ``(N, 5)`` current joints; :param target: ``(N, 3)`` base-frame grasp points.
        :return: ``(feasible (N,) bool, q_new (N, 5))`` with ``q_new = q`` where infeasible.
        """
        q1c, q2c, q3c, q4c = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        px, py, h_t = target[:, 0] - MOUNT_X, target[:, 1], target[:, 2] - MOUNT_Z
        rho = np.hypot(px, py)
        c1c, s1c = np.cos(q1c), np.sin(q1c)
        behind = px * c1c + py * s1c < 0.0  # target on the far side of the joint-1 axis
        ang = np.arctan2(py, px)
        q1 = np.where(rho < 1e-12, q1c, np.where(behind, _wrap(ang + np.pi), ang))
        r_t = np.where(behind, -rho, rho)

        # damped-least-squares prediction of the pitch change of the minimal joint step
        t3 = q2c + q3c
        t4 = t3 + q4c
        s2, c2, s3_, c3_, s4, c4 = np.sin(q2c), np.cos(q2c), np.sin(t3), np.cos(t3), np.sin(t4), np.cos(t4)
        jr3 = D5 * c4
        jr2 = A3 * c3_ + jr3
        jr1 = A2 * c2 + jr2
        jh3 = -D5 * s4
        jh2 = -A3 * s3_ + jh3
        jh1 = -A2 * s2 + jh2
        dr = r_t - (A1 + A2 * s2 + A3 * s3_ + D5 * s4)
        dh = h_t - (D1 + A2 * c2 + A3 * c3_ + D5 * c4)
        lam2 = DLS_DAMPING**2
        m11 = jr1 * jr1 + jr2 * jr2 + jr3 * jr3 + lam2
        m12 = jr1 * jh1 + jr2 * jh2 + jr3 * jh3
        m22 = jh1 * jh1 + jh2 * jh2 + jh3 * jh3 + lam2
        det = m11 * m22 - m12 * m12
        y1 = (m22 * dr - m12 * dh) / det
        y2 = (m11 * dh - m12 * dr) / det
        dphi = y1 * (jr1 + jr2 + jr3) + y2 * (jh1 + jh2 + jh3)

        offsets = np.broadcast_to(PITCH_OFFSETS, (q.shape[0], PITCH_OFFSETS.size)).copy()
        offsets[:, 0] = dphi
        offsets[:, 2] = _wrap(np.arctan2(r_t - A1, h_t - D1) - t4)
        offsets[:, 3] = 0.5 * offsets[:, 2]
        phi = t4[:, None] + offsets  # (N, P)
        sphi, cphi = np.sin(phi), np.cos(phi)
        rw = r_t[:, None] - A1 - D5 * sphi  # wrist relative to joint 2
        hw = h_t[:, None] - D1 - D5 * cphi
        cos3 = (rw * rw + hw * hw - (A2 * A2 + A3 * A3)) / (2 * A2 * A3)
        # wrist, joint 5, grasp point do not depend on the elbow branch: check them per pitch
        r_wr, h_wr = rw + A1, hw + D1
        z_wr, z_j5, z_ee = MOUNT_Z + h_wr, MOUNT_Z + h_wr + WRIST_TO_J5 * cphi, MOUNT_Z + h_t[:, None]
        r_j5 = r_wr + WRIST_TO_J5 * sphi
        c1, s1 = np.cos(q1)[:, None], np.sin(q1)[:, None]
        x3 = np.stack([MOUNT_X + r_wr * c1, MOUNT_X + r_j5 * c1, np.broadcast_to(target[:, 0:1], r_wr.shape)], -1)
        y3 = np.stack([r_wr * s1, r_j5 * s1, np.broadcast_to(target[:, 1:2], r_wr.shape)], -1)
        z3 = np.stack([z_wr, z_j5, np.broadcast_to(z_ee, r_wr.shape)], -1)
        low = (z3 < MIN_ARM_HEIGHT) | (
            (z3 < CHASSIS_TOP + ARM_RADIUS) & (np.abs(x3) < CHASSIS_HALF_X + ARM_RADIUS)
            & (np.abs(y3) < CHASSIS_HALF_Y + ARM_RADIUS)
        )
        mx = x3 - MOUNT_X
        column = (z3 < CHASSIS_TOP + D1 - 0.04) & (mx * mx + y3 * y3 < (COLUMN_RADIUS + ARM_RADIUS) ** 2)
        pitch_ok = (np.abs(cos3) <= 1.0) & ~(low | column).any(axis=-1)  # (N, P)

        q3 = np.arccos(np.clip(cos3, -1.0, 1.0))[:, :, None] * np.array([1.0, -1.0])  # (N, P, 2)
        q2 = _wrap(np.arctan2(rw, hw)[:, :, None] - np.arctan2(A3 * np.sin(q3), A2 + A3 * np.cos(q3)))
        q4 = _wrap(phi[:, :, None] - q2 - q3)
        # elbow point (the only one that depends on the branch)
        r_el = A1 + A2 * np.sin(q2)
        z_el = MOUNT_Z + D1 + A2 * np.cos(q2)
        x_el = MOUNT_X + r_el * c1[:, :, None]
        y_el = r_el * s1[:, :, None]
        ok = pitch_ok[:, :, None] & ~((z_el < MIN_ARM_HEIGHT) | (
            (z_el < CHASSIS_TOP + ARM_RADIUS) & (np.abs(x_el) < CHASSIS_HALF_X + ARM_RADIUS)
            & (np.abs(y_el) < CHASSIS_HALF_Y + ARM_RADIUS)))
        d1 = np.abs(q1 - q1c)[:, None, None]
        d2 = np.abs(q2 - q2c[:, None, None])
        d3 = np.abs(q3 - q3c[:, None, None])
        d4 = np.abs(q4 - q4c[:, None, None])
        ok &= (q1 >= JOINT_LOWER[0])[:, None, None] & (q1 <= JOINT_UPPER[0])[:, None, None]
        ok &= (q2 >= JOINT_LOWER[1]) & (q2 <= JOINT_UPPER[1])
        ok &= (q3 >= JOINT_LOWER[2]) & (q3 <= JOINT_UPPER[2])
        ok &= (q4 >= JOINT_LOWER[3]) & (q4 <= JOINT_UPPER[3])
        ok &= np.maximum(np.maximum(d1, d2), np.maximum(d3, d4)) <= self.max_joint_step
        n = q.shape[0]
        cost = np.where(ok, d1 * d1 + d2 * d2 + d3 * d3 + d4 * d4, np.inf).reshape(n, -1)
        best = np.argmin(cost, axis=1)
        rows = np.arange(n)
        feasible = np.isfinite(cost[rows, best])
        q_new = q.copy()
        q_new[:, 0] = np.where(feasible, q1, q1c)
        q_new[:, 1] = np.where(feasible, q2.reshape(n, -1)[rows, best], q2c)
        q_new[:, 2] = np.where(feasible, q3.reshape(n, -1)[rows, best], q3c)
        q_new[:, 3] = np.where(feasible, q4.reshape(n, -1)[rows, best], q4c)
        return feasible, q_new

    # ------------------------------------------------------------------ the model
    def sample_initial_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Robots facing each other across the origin, base distance uniform in
        ``initial_distance``, robot_1 offset sideways uniformly in ``+-initial_lateral``, each
        heading perturbed uniformly in ``+-initial_yaw``; arm joints uniform in a "ready" box
        (q1 +-60 deg, q2 -20..50, q3 0..110, q4 -10..90 deg, q5 0); collision-free and not
        already successful (rejection sampling)."""
        n = check_positive_int("n", n)
        out = np.empty((0, self.state_dim))
        low_q = np.deg2rad([-60.0, -20.0, 0.0, -10.0, 0.0])
        high_q = np.deg2rad([60.0, 50.0, 110.0, 90.0, 0.0])
        while out.shape[0] < n:
            m = 2 * (n - out.shape[0]) + 8
            dist = rng.uniform(*self.initial_distance, size=m)
            lateral = rng.uniform(-self.initial_lateral, self.initial_lateral, size=m)
            yaw = rng.uniform(-self.initial_yaw, self.initial_yaw, size=(m, 2))
            q = rng.uniform(low_q, high_q, size=(m, 2, 5))
            s = np.zeros((m, N_ROBOTS, ROBOT_DIM))
            s[:, 0, 0], s[:, 0, 1], s[:, 0, 2] = -dist / 2, -lateral / 2, yaw[:, 0]
            s[:, 1, 0], s[:, 1, 1], s[:, 1, 2] = dist / 2, lateral / 2, _wrap(np.pi + yaw[:, 1])
            s[:, :, 3:] = q
            s = s.reshape(m, -1)
            good = ~self.in_collision(s) & ~self.success(s)
            out = np.concatenate([out, s[good]])
        return out[:n]

    def dynamics(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Both robots act at once. A base action translates the base (blocked at the arena
        border); an arm action moves the grasp point by ``ee_step`` through :meth:`solve_arm_step`
        (blocked when infeasible). Then inter-robot collisions: if the joint outcome collides,
        a robot keeps its move only if it alone is collision-free and the other's alone is not;
        otherwise the colliding robots stay. Reward and success are those of the next state.

        Runs the numba-compiled loop of :mod:`qcp_envs.scenarios._youbot_kernel` (compiled on first
        use and cached on disk), which computes the numpy model :meth:`_dynamics_numpy` state by
        state; without numba, the numpy model itself. Actions outside ``[0, 10)`` raise ValueError.
        """
        kernel = _compiled()
        if kernel is None:
            return self._dynamics_numpy(states, actions)
        states = np.asarray(states, dtype=np.float64)
        batch = states.shape[0]
        states = np.ascontiguousarray(states.reshape(batch, N_ROBOTS * ROBOT_DIM))
        actions = np.ascontiguousarray(actions, dtype=np.int64).reshape(batch, N_ROBOTS)
        nxt = np.empty_like(states)
        rewards = np.empty(batch)
        success = np.empty(batch, dtype=bool)
        tolerance = math.inf if self.success_base_tolerance is None else self.success_base_tolerance
        kernel.dynamics(states, actions, self._base_dirs, self._arm_dirs, self.arena_half_size,
                        self.max_joint_step, self.base_weight, self.ee_weight, self.desired_base_distance,
                        self.base_scale, self.ee_scale, self.handover_distance, tolerance, nxt, rewards, success)
        return nxt, rewards, success

    def compiled_kernel(self):
        """:meth:`dynamics`, :meth:`features` and :meth:`agent_view` compiled (the kernel of
        :mod:`qcp_envs.scenarios._youbot_kernel`), with this game's constants; None without numba
        or where a subclass changes the model."""
        from qcp_envs.kernels import model_of

        kernel = _compiled()
        if kernel is None or not model_of(self, YoubotHandoverScenario):
            return None
        tolerance = math.inf if self.success_base_tolerance is None else self.success_base_tolerance
        return kernel.KERNEL._replace(params=kernel.YoubotHandoverParams(
            np.ascontiguousarray(self._base_dirs, dtype=np.float64), np.ascontiguousarray(self._arm_dirs, dtype=np.float64),
            *(float(v) for v in (self.arena_half_size, self.max_joint_step, self.base_weight, self.ee_weight,
                                 self.desired_base_distance, self.base_scale, self.ee_scale, self.handover_distance,
                                 tolerance))))

    def _dynamics_numpy(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`dynamics` in numpy, batched: the reference model (the single source of truth)."""
        states = np.asarray(states, dtype=np.float64)
        batch = states.shape[0]
        cur = states.reshape(batch * N_ROBOTS, ROBOT_DIM)  # row 2 b + i: robot i of state b (a view)
        act = np.asarray(actions, dtype=np.int64).reshape(-1)
        prop = cur.copy()
        moved = np.zeros(batch * N_ROBOTS, dtype=bool)

        is_base = act >= N_ARM_ACTIONS
        idx = np.flatnonzero(is_base)
        if idx.size:
            d = self._base_dirs[act[idx] - N_ARM_ACTIONS]
            c, s = np.cos(cur[idx, 2]), np.sin(cur[idx, 2])
            nx = cur[idx, 0] + c * d[:, 0] - s * d[:, 1]
            ny = cur[idx, 1] + s * d[:, 0] + c * d[:, 1]
            inside = (np.abs(nx) <= self.arena_half_size) & (np.abs(ny) <= self.arena_half_size)
            prop[idx, 0] = np.where(inside, nx, cur[idx, 0])
            prop[idx, 1] = np.where(inside, ny, cur[idx, 1])
            moved[idx] = inside
        idx = np.flatnonzero(~is_base)
        if idx.size:
            q = cur[idx, 3:]
            feasible, q_new = self.solve_arm_step(q, ee_base(q) + self._arm_dirs[act[idx]])
            prop[idx, 3:] = q_new
            moved[idx] = feasible

        # arm points of the current and the proposed configurations, in one pass
        both_cfg = np.concatenate([cur, prop])
        x, y, z = arm_points_base(both_cfg[:, 3:])
        wx, wy = _to_world(both_cfg, x, y)
        nb = batch * N_ROBOTS
        cur_pts = (wx[:nb], wy[:nb], z[:nb])
        prop_pts = (wx[nb:], wy[nb:], z[nb:])

        def robot(pts, i):
            return tuple(a[i::2] for a in pts)

        hit = _pair_collision(prop[0::2], robot(prop_pts, 0), prop[1::2], robot(prop_pts, 1))
        m2 = moved.reshape(batch, N_ROBOTS)
        accept = m2 & ~hit[:, None]
        redo = np.flatnonzero(hit & m2.any(axis=1))
        if redo.size:  # rare: decide who may move alone
            r0, r1 = 2 * redo, 2 * redo + 1
            sub = lambda pts, rows: tuple(a[rows] for a in pts)  # noqa: E731
            only0 = _pair_collision(prop[r0], sub(prop_pts, r0), cur[r1], sub(cur_pts, r1))
            only1 = _pair_collision(cur[r0], sub(cur_pts, r0), prop[r1], sub(prop_pts, r1))
            accept[redo, 0] = m2[redo, 0] & ~only0 & only1
            accept[redo, 1] = m2[redo, 1] & ~only1 & only0
        acc = accept.reshape(-1)
        nxt = np.where(acc[:, None], prop, cur)
        # next grasp points (world) and features without a second FK pass
        ee_x = np.where(acc, wx[nb:, 4], wx[:nb, 4])
        ee_y = np.where(acc, wy[nb:, 4], wy[:nb, 4])
        ee_z = np.where(acc, z[nb:, 4], z[:nb, 4])
        nxt = nxt.reshape(batch, N_ROBOTS * ROBOT_DIM)
        d_base = np.hypot(nxt[:, ROBOT_DIM] - nxt[:, 0], nxt[:, ROBOT_DIM + 1] - nxt[:, 1])
        d_ee = np.sqrt((ee_x[1::2] - ee_x[0::2]) ** 2 + (ee_y[1::2] - ee_y[0::2]) ** 2 + (ee_z[1::2] - ee_z[0::2]) ** 2)
        return nxt, self._reward(d_base, d_ee), self._success(d_base, d_ee)

    # ------------------------------------------------------------------ reward, success, features
    def _reward(self, d_base: np.ndarray, d_ee: np.ndarray) -> np.ndarray:
        base_term = 1.0 / (1.0 + np.abs(d_base - self.desired_base_distance) / self.base_scale)
        return self.base_weight * base_term + self.ee_weight / (1.0 + d_ee / self.ee_scale)

    def _success(self, d_base: np.ndarray, d_ee: np.ndarray) -> np.ndarray:
        ok = d_ee <= self.handover_distance
        if self.success_base_tolerance is not None:
            ok &= np.abs(d_base - self.desired_base_distance) <= self.success_base_tolerance
        return ok

    def _distances(self, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        f = self.features(states)
        return np.hypot(f[:, 0], f[:, 1]), np.sqrt(f[:, 2] ** 2 + f[:, 3] ** 2 + f[:, 4] ** 2)

    def reward(self, states: np.ndarray) -> np.ndarray:
        """Shaped reward of states, ``(B,)`` in [0, 1]; 1 only at base distance
        ``desired_base_distance`` with coincident grasp points."""
        return self._reward(*self._distances(states))

    def success(self, states: np.ndarray) -> np.ndarray:
        """``(B,)`` bool: the hand-over is possible in these states."""
        return self._success(*self._distances(states))

    def features(self, states: np.ndarray) -> np.ndarray:
        """The 5 features (compiled, like :meth:`dynamics`; :meth:`_features_numpy` is the model)."""
        kernel = _compiled()
        if kernel is None:
            return self._features_numpy(states)
        states = np.ascontiguousarray(np.asarray(states, dtype=np.float64).reshape(-1, self.state_dim))
        out = np.empty((states.shape[0], 5))
        kernel.features(states, out)
        return out

    def _features_numpy(self, states: np.ndarray) -> np.ndarray:
        states = np.asarray(states, dtype=np.float64).reshape(-1, self.state_dim)
        ee = self.ee_positions(states)
        out = np.empty((states.shape[0], 5))
        out[:, 0:2] = states[:, ROBOT_DIM:ROBOT_DIM + 2] - states[:, 0:2]
        out[:, 2:5] = ee[:, 1] - ee[:, 0]
        return out

    # ------------------------------------------------------------------ pybullet
    @staticmethod
    def urdf_path() -> str:
        """Filesystem path of the packaged URDF."""
        return str(resources.files("qcp_envs").joinpath("assets", "youbot.urdf"))

    @property
    def bullet_client_id(self) -> int | None:
        """The pybullet client id while one is open (after a render or a verification), else None."""
        return self._client[0]

    def _bullet(self) -> int:
        if self._client[0] is not None:
            return self._client[0]
        import pybullet as p

        cid = p.connect(p.DIRECT)
        if cid < 0:  # pragma: no cover
            raise RuntimeError("could not open a pybullet DIRECT client")
        self._client[0] = cid
        with resources.as_file(resources.files("qcp_envs").joinpath("assets", "youbot.urdf")) as path:
            bodies = tuple(p.loadURDF(str(path), useFixedBase=True, physicsClientId=cid) for _ in range(N_ROBOTS))
        self._bodies = bodies  # type: ignore[assignment]
        self._joint_index = {}
        for j in range(p.getNumJoints(bodies[0], physicsClientId=cid)):
            info = p.getJointInfo(bodies[0], j, physicsClientId=cid)
            self._joint_index[info[1].decode()] = j
            self._joint_index["link:" + info[12].decode()] = j
        self._base_inertial_offset = list(p.getDynamicsInfo(bodies[0], -1, physicsClientId=cid)[3])
        for body, colour in zip(bodies, ROBOT_COLOURS):
            p.changeVisualShape(body, -1, rgbaColor=colour, physicsClientId=cid)
            for finger in ("gripper_finger_joint_left", "gripper_finger_joint_right"):
                p.resetJointState(body, self._joint_index[finger], FINGER_OPENING, physicsClientId=cid)
        floor_vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[3, 3, 0.005], rgbaColor=[0.82, 0.82, 0.80, 1],
                                        physicsClientId=cid)
        p.createMultiBody(0, -1, floor_vis, basePosition=[0, 0, -0.005], physicsClientId=cid)
        ball_vis = p.createVisualShape(p.GEOM_SPHERE, radius=0.025, rgbaColor=[0.95, 0.85, 0.1, 1],
                                       physicsClientId=cid)
        self._ball = p.createMultiBody(0, -1, ball_vis, basePosition=[0, 0, 1], physicsClientId=cid)
        return cid

    def sync_pybullet(self, state: np.ndarray) -> tuple[int, tuple[int, int]]:
        """Place both pybullet bodies at ``state`` (``(state_dim,)``) and return (client id, bodies)."""
        import pybullet as p

        cid = self._bullet()
        robots = np.asarray(state, dtype=np.float64).reshape(N_ROBOTS, ROBOT_DIM)
        assert self._bodies is not None
        for body, (x, y, yaw, *q) in zip(self._bodies, robots):
            # pybullet places the base by its inertial (centre-of-mass) frame, not the URDF link frame
            orn = p.getQuaternionFromEuler([0, 0, yaw])
            pos, _ = p.multiplyTransforms([x, y, 0.0], orn, self._base_inertial_offset, [0, 0, 0, 1])
            p.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=cid)
            for name, angle in zip(JOINT_NAMES, q):
                p.resetJointState(body, self._joint_index[name], float(angle), physicsClientId=cid)
        return cid, self._bodies

    def pybullet_kinematic_points(self, state: np.ndarray) -> np.ndarray:
        """:data:`KINEMATIC_POINTS` of both arms computed by pybullet, ``(2, 5, 3)``."""
        import pybullet as p

        cid, bodies = self.sync_pybullet(state)
        out = np.empty((N_ROBOTS, len(KINEMATIC_LINKS), 3))
        for i, body in enumerate(bodies):
            for k, link in enumerate(KINEMATIC_LINKS):
                ls = p.getLinkState(body, self._joint_index["link:" + link], computeForwardKinematics=True,
                                    physicsClientId=cid)
                out[i, k] = ls[4]
        return out

    def pybullet_bases_overlap(self, state: np.ndarray) -> bool:
        """Does pybullet find the two chassis collision boxes touching or penetrating?"""
        import pybullet as p

        cid, (b0, b1) = self.sync_pybullet(state)
        p.performCollisionDetection(physicsClientId=cid)
        pts = p.getClosestPoints(b0, b1, distance=0.0, linkIndexA=-1, linkIndexB=-1, physicsClientId=cid)
        return any(pt[8] < 0.0 for pt in pts)

    def render(self, state: np.ndarray, width: int = 400, height: int = 400) -> np.ndarray:
        """TinyRenderer picture (pybullet DIRECT) from the side of the pair, the ball in robot_0's gripper."""
        import pybullet as p

        width = check_positive_int("width", width)
        height = check_positive_int("height", height)
        state = np.asarray(state, dtype=np.float64).reshape(self.state_dim)
        cid, _ = self.sync_pybullet(state)
        ee = self.ee_positions(state[None])[0]
        p.resetBasePositionAndOrientation(self._ball, ee[0].tolist(), [0, 0, 0, 1], physicsClientId=cid)
        robots = state.reshape(N_ROBOTS, ROBOT_DIM)
        mid = robots[:, :2].mean(axis=0)
        axis = robots[1, :2] - robots[0, :2]
        heading = math.degrees(math.atan2(axis[1], axis[0])) if np.hypot(*axis) > 1e-9 else 0.0
        spread = float(np.hypot(*axis))
        view = p.computeViewMatrixFromYawPitchRoll(
            cameraTargetPosition=[float(mid[0]), float(mid[1]), 0.38], distance=0.7 + 0.75 * spread,
            yaw=heading + 20.0, pitch=-28.0, roll=0.0, upAxisIndex=2, physicsClientId=cid,
        )
        proj = p.computeProjectionMatrixFOV(fov=50.0, aspect=width / height, nearVal=0.05, farVal=20.0,
                                            physicsClientId=cid)
        _, _, rgba, _, _ = p.getCameraImage(width, height, view, proj, renderer=p.ER_TINY_RENDERER,
                                            lightDirection=[0.6, -0.4, 1.0], shadow=0, physicsClientId=cid)
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()

    def close(self) -> None:
        """Disconnect the pybullet client, if one was opened (idempotent)."""
        _disconnect(self._client)
        self._bodies = None
        self._ball = None
