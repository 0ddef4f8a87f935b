"""YoubotHandover's dynamics and features compiled with numba: the numpy model of
:mod:`qcp_envs.scenarios.youbot_handover` (``_dynamics_numpy``, ``solve_arm_step`` and
``_features_numpy``, the single source of truth) written as one loop over states, formula for
formula and in numpy's order of operations, so that it gives the same results to rounding: numba
calls the C library's ``sin`` / ``acos`` / ``atan2``, numpy may use its own SIMD versions (on
AVX-512 machines its ``arccos`` and ``arctan2`` differ in the last bit), so next states differ by
up to about 1e-14. tests/test_youbot_dynamics.py checks them equal to 1e-12 on every rule of the
model; the numpy model is what is checked against pybullet.

What is faster than in numpy beyond the loop itself (measured with perf; libm's sin / cos / acos /
atan2 are about half of what is left):

* **IK candidates are pruned exactly.** The numpy model evaluates all 18 pitch candidates on both
  elbow branches and takes the feasible one of least cost ``sum(dq**2)``. Here the candidates are
  visited in the numpy order and each is first bounded from below, and skipped when its bound
  already exceeds the best cost found. The pitch change ``o`` of a candidate is the sum of the
  changes of q2, q3, q4 (modulo 2 pi), so ``cost >= dq1**2 + dist(o, 2 pi Z)**2 / 3`` before
  anything is computed; for the 15 fixed pitch changes, ``cos(q3)`` by the angle-addition formula
  (no sin / cos) and ``|acos a - acos b| >= |a - b|`` bound ``dq3`` before its sin, cos and acos;
  once q3 is known, ``cost >= dq1**2 + dq3**2 + dist(o - dq3, 2 pi Z)**2 / 2``. A skipped
  candidate costs more than the best (the bounds keep a margin of 1e-9 for rounding), so the
  minimum and its tie-breaking (the first candidate in the numpy order) are those of the numpy
  model. Measured on random walks, per arm step: 3 of the 18 pitches need their sin and cos, 2 of
  the 36 candidates are solved in full.
* Checks that rule out a whole arm step (q1 outside its limits or moving too far, the target
  inside the floor or the own body, the target out of reach) end it before any candidate.
* Forward kinematics: a base move keeps the arm's base-frame points; a solved arm step reuses the
  sines of its solution.
* No array views inside the loop: each view costs two atomic reference-count updates, which were
  a tenth of the run time.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from qcp_envs.kernels import GameKernel, njit, register_kernel, team_view

from qcp_envs.scenarios._youbot_geometry import (
    A1,
    A2,
    A3,
    ARM_RADIUS,
    CHASSIS_HALF_X,
    CHASSIS_HALF_Y,
    CHASSIS_TOP,
    COLUMN_RADIUS,
    COLUMN_TOP,
    D1,
    D5,
    DLS_DAMPING,
    JOINT_LOWER,
    JOINT_UPPER,
    MIN_ARM_HEIGHT,
    MOUNT_X,
    MOUNT_Z,
    N_ARM_ACTIONS,
    PITCH_OFFSETS,
    WRIST_TO_J5,
)

# The constants of the numpy expressions, evaluated as numpy evaluates them (Python floats, left to
# right), so that the compiled comparisons use the very same numbers.
_PI = np.pi
_TWO_PI = 2.0 * np.pi
_OWN_BOX_TOP = CHASSIS_TOP + ARM_RADIUS
_OWN_BOX_X = CHASSIS_HALF_X + ARM_RADIUS
_OWN_BOX_Y = CHASSIS_HALF_Y + ARM_RADIUS
_OWN_COLUMN_TOP = CHASSIS_TOP + D1 - 0.04
_COLUMN_R2 = (COLUMN_RADIUS + ARM_RADIUS) ** 2
_OTHER_COLUMN_TOP = COLUMN_TOP + ARM_RADIUS
_A23_SQ = A2 * A2 + A3 * A3
_TWO_A2_A3 = 2 * A2 * A3
_ELBOW_Z0 = MOUNT_Z + D1
_LAM2 = DLS_DAMPING**2
_Q_LOW = tuple(float(v) for v in JOINT_LOWER[:4])
_Q_HIGH = tuple(float(v) for v in JOINT_UPPER[:4])
_OFFSETS = np.ascontiguousarray(PITCH_OFFSETS, dtype=np.float64)
_N_PITCH = len(PITCH_OFFSETS)
_COS_OFFSETS = np.cos(_OFFSETS)
_SIN_OFFSETS = np.sin(_OFFSETS)
_REACH = A2 + A3  #: longest joint 2 - wrist distance
#: slack of the candidate lower bounds (cost units, rad^2) against rounding: a candidate is
#: skipped only when its bound exceeds the best cost by more than this
_BOUND_MARGIN = 1e-9
#: slack of cos(q3) computed through the angle-addition formula (its error is below 1e-13)
_COS_SLACK = 1e-12
_INFEASIBLE = (False, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
# the bounds multiply where the model divides (a division takes several multiplications' time)
_THIRD = 1.0 / 3.0
_INV_TWO_A2_A3 = 1.0 / _TWO_A2_A3


@njit
def _wrap(angle):
    """``_wrap``: ``(angle + pi) % (2 pi) - pi`` as numpy computes it, without the remainder in the
    usual ranges (there ``x - 2 pi`` is exact, Sterbenz, and numpy's ``fmod(x, 2 pi)`` is ``x``)."""
    x = angle + _PI
    if 0.0 <= x < _TWO_PI:
        return x - _PI
    if _TWO_PI <= x < 2.0 * _TWO_PI:
        return (x - _TWO_PI) - _PI
    if -_TWO_PI < x < 0.0:
        return (x + _TWO_PI) - _PI
    return x % _TWO_PI - _PI


@njit
def _dist_2pi(angle):
    """Distance of ``angle`` to the nearest multiple of 2 pi (no remainder for |angle| <= pi)."""
    a = abs(angle)
    return a if a <= _PI else abs(_wrap(angle))


@njit
def _hits_own_box(x, y, z):
    """Below the floor clearance or inside the own chassis grown by the link radius."""
    return z < MIN_ARM_HEIGHT or (z < _OWN_BOX_TOP and abs(x) < _OWN_BOX_X and abs(y) < _OWN_BOX_Y)


@njit
def _in_own_column(x, y, z):
    mx = x - MOUNT_X
    return z < _OWN_COLUMN_TOP and mx * mx + y * y < _COLUMN_R2


@njit
def _split_bound(o, m, sign):
    """``min D**2 + (o - D)**2 / 2`` over ``D`` with ``sign * D >= m`` (any ``D`` for sign 0): the
    least cost of a pitch change ``o`` shared by q3 (``D``) and q2 + q4 (the rest, split evenly)."""
    d = o * _THIRD
    if sign == 0 or sign * d >= m:
        return o * o * _THIRD
    d = sign * m
    return d * d + (o - d) * (o - d) * 0.5


@njit
def _elbow_bound(g, cq, q3c, o, max_step):
    """A lower bound of ``dq3**2 + (o - dq3)**2 / 2`` over both elbow branches of a pitch change
    ``o`` (|o| <= 0.5) whose ``cos(q3)`` is ``g`` to :data:`_COS_SLACK`, without its ``acos``;
    inf when neither branch can move q3 by at most ``max_step``. ``cq = cos(q3c)``.

    ``acos`` is decreasing with slope at least ``1 / sqrt(1 - min(g, cq)**2)`` between two values of
    one sign (1 otherwise), which bounds ``|acos(g) - |q3c||`` (for |q3c| <= pi) and gives its
    sign; a branch on the other side of zero from q3c moves q3 by at least ``|q3c|``."""
    diff = g - cq
    if abs(diff) > _COS_SLACK and abs(q3c) <= _PI:
        slope = 1.0 / math.sqrt(1.0 - min(g * g, cq * cq) + 1e-9) if g * cq > 0.0 else 1.0
        m_cos = (abs(diff) - _COS_SLACK) * slope
        s_cos = -1 if diff > 0.0 else 1  # the sign of acos(g) - acos(cq)
    else:
        m_cos, s_cos = 0.0, 0
    bound = math.inf
    m, sign = (m_cos, s_cos) if q3c >= 0.0 else (-q3c, 1)  # q3 = acos(g) >= 0
    if m <= max_step:
        bound = _split_bound(o, m, sign)
    m, sign = (m_cos, -s_cos) if q3c <= 0.0 else (q3c, -1)  # q3 = -acos(g) <= 0
    if m <= max_step:
        bound = min(bound, _split_bound(o, m, sign))
    return bound


@njit
def solve_arm_step(q1c, q2c, q3c, q4c, s2, c2, s3_, c3_, s4, c4, c1c, s1c, tx, ty, tz, max_step):
    """One row of ``YoubotHandoverScenario.solve_arm_step``: joints ``q1c..q4c`` (with the sines
    and cosines of q2, q2 + q3, q2 + q3 + q4, q1 the caller has already computed), base-frame
    target ``(tx, ty, tz)``. Returns ``(feasible, q1, q2, q3, q4, cos q1, sin q1, sin q2, cos q2)``
    of the solution (the sines for its forward kinematics; meaningless when infeasible)."""
    px, py, h_t = tx - MOUNT_X, ty, tz - MOUNT_Z
    rho = math.hypot(px, py)
    behind = px * c1c + py * s1c < 0.0
    if rho < 1e-12:
        q1 = q1c
    elif behind:
        q1 = _wrap(math.atan2(py, px) + _PI)
    else:
        q1 = math.atan2(py, px)
    r_t = -rho if behind else rho
    # whole-step verdicts: joint 1, and the grasp point itself (the same for every candidate)
    d1 = abs(q1 - q1c)
    if not (q1 >= _Q_LOW[0] and q1 <= _Q_HIGH[0] and d1 <= max_step):
        return _INFEASIBLE
    z_ee = MOUNT_Z + h_t
    if _hits_own_box(tx, ty, z_ee) or _in_own_column(tx, ty, z_ee):
        return _INFEASIBLE
    # out of reach at every pitch: the wrist is at least |target - joint 2| - D5 from joint 2
    reach = math.hypot(r_t - A1, h_t - D1)
    if reach - D5 > _REACH + 1e-9:
        return _INFEASIBLE

    # damped-least-squares prediction of the pitch change of the minimal joint step
    t4 = q2c + q3c + q4c
    jr3 = D5 * c4
    jr2 = A3 * c3_ + jr3
    jr1 = A2 * c2 + jr2
    jh3 = -D5 * s4
    jh2 = -A3 * s3_ + jh3
    jh1 = -A2 * s2 + jh2
    dr = r_t - (A1 + A2 * s2 + A3 * s3_ + D5 * s4)
    dh = h_t - (D1 + A2 * c2 + A3 * c3_ + D5 * c4)
    m11 = jr1 * jr1 + jr2 * jr2 + jr3 * jr3 + _LAM2
    m12 = jr1 * jh1 + jr2 * jh2 + jr3 * jh3
    m22 = jh1 * jh1 + jh2 * jh2 + jh3 * jh3 + _LAM2
    det = m11 * m22 - m12 * m12
    y1 = (m22 * dr - m12 * dh) / det
    y2 = (m11 * dh - m12 * dr) / det
    dphi = y1 * (jr1 + jr2 + jr3) + y2 * (jh1 + jh2 + jh3)
    # the pitch change that stretches the arm towards the target (slots 2, 3) needs an atan2, and
    # is rarely competitive: bound it first by |x|**2 >= 2 (1 - cos x), x the angle between the
    # last link and the direction to the target
    cos_x = ((r_t - A1) * s4 + (h_t - D1) * c4) / reach if reach > 0.0 else 1.0
    stretch_sq = 2.0 * (1.0 - cos_x) - 1e-12
    stretch = math.nan

    c1, s1 = math.cos(q1), math.sin(q1)
    cq = math.cos(q3c)
    d1_sq = d1 * d1
    best = math.inf
    sol = _INFEASIBLE
    for k in range(_N_PITCH):
        if k == 0:
            off = dphi
        elif k == 2 or k == 3:
            if d1_sq + (stretch_sq if k == 2 else 0.25 * stretch_sq) * _THIRD - _BOUND_MARGIN > best:
                continue
            if stretch != stretch:
                stretch = _wrap(math.atan2(r_t - A1, h_t - D1) - t4)
            off = stretch if k == 2 else 0.5 * stretch
        else:
            off = _OFFSETS[k]
        bound = _dist_2pi(off)
        if d1_sq + bound * bound * _THIRD - _BOUND_MARGIN > best:
            continue
        if k == 1 or k > 3:  # a fixed pitch change: its cos(q3) without sin / cos / acos first
            sphi = s4 * _COS_OFFSETS[k] + c4 * _SIN_OFFSETS[k]
            cphi = c4 * _COS_OFFSETS[k] - s4 * _SIN_OFFSETS[k]
            rw = r_t - A1 - D5 * sphi
            hw = h_t - D1 - D5 * cphi
            g = (rw * rw + hw * hw - _A23_SQ) * _INV_TWO_A2_A3
            if abs(g) > 1.0 + _COS_SLACK:
                continue
            if d1_sq + _elbow_bound(g, cq, q3c, off, max_step) - _BOUND_MARGIN > best:
                continue
        phi = t4 + off
        sphi, cphi = math.sin(phi), math.cos(phi)
        rw = r_t - A1 - D5 * sphi  # wrist relative to joint 2
        hw = h_t - D1 - D5 * cphi
        cos3 = (rw * rw + hw * hw - _A23_SQ) / _TWO_A2_A3
        if not abs(cos3) <= 1.0:
            continue
        # wrist and joint 5 (the same on both elbow branches)
        r_wr, h_wr = rw + A1, hw + D1
        z_wr = MOUNT_Z + h_wr
        z_j5 = MOUNT_Z + h_wr + WRIST_TO_J5 * cphi
        r_j5 = r_wr + WRIST_TO_J5 * sphi
        x_wr, y_wr = MOUNT_X + r_wr * c1, r_wr * s1
        x_j5, y_j5 = MOUNT_X + r_j5 * c1, r_j5 * s1
        if (_hits_own_box(x_wr, y_wr, z_wr) or _hits_own_box(x_j5, y_j5, z_j5)
                or _in_own_column(x_wr, y_wr, z_wr) or _in_own_column(x_j5, y_j5, z_j5)):
            continue
        q3_up = math.acos(min(max(cos3, -1.0), 1.0))
        solved = False
        for branch in range(2):
            q3 = q3_up if branch == 0 else -q3_up
            if not (q3 >= _Q_LOW[2] and q3 <= _Q_HIGH[2]):
                continue
            d3 = abs(q3 - q3c)
            if not d3 <= max_step:
                continue
            bound = _dist_2pi(off - (q3 - q3c))
            if d1_sq + d3 * d3 + bound * bound * 0.5 - _BOUND_MARGIN > best:
                continue
            if not solved:  # shared by the two branches (sin and atan2 are odd)
                alpha = math.atan2(rw, hw)
                beta = math.atan2(A3 * math.sin(q3_up), A2 + A3 * math.cos(q3_up))
                solved = True
            q2 = _wrap(alpha - (beta if branch == 0 else -beta))
            if not (q2 >= _Q_LOW[1] and q2 <= _Q_HIGH[1]):
                continue
            d2 = abs(q2 - q2c)
            if not d2 <= max_step:
                continue
            q4 = _wrap(phi - q2 - q3)
            if not (q4 >= _Q_LOW[3] and q4 <= _Q_HIGH[3]):
                continue
            d4 = abs(q4 - q4c)
            if not d4 <= max_step:
                continue
            cost = d1 * d1 + d2 * d2 + d3 * d3 + d4 * d4
            if not cost < best:  # strict: the first of equal candidates, as numpy's argmin
                continue
            s2n, c2n = math.sin(q2), math.cos(q2)
            r_el = A1 + A2 * s2n
            if _hits_own_box(MOUNT_X + r_el * c1, r_el * s1, _ELBOW_Z0 + A2 * c2n):
                continue
            best = cost
            sol = (True, q1, q2, q3, q4, c1, s1, s2n, c2n)
    return sol


CUR, PROP = 0, 1  #: the configurations in the arm-point arrays


# The arm points of the two configurations (current, proposed) of the two robots live in one
# array ``pts[configuration, robot, x / y / z, point]``; the helpers index it instead of taking
# views of it (a view costs two atomic reference-count updates, a tenth of the run time).
@njit
def _arm_points(c1, s1, s2, c2, s3, c3, s4, c4, pts, cfg, i):
    """``arm_points_base`` of one configuration (the sines and cosines of q1, q2, q2 + q3,
    q2 + q3 + q4) into ``pts[cfg, i]``."""
    r1 = A1 + A2 * s2
    h1 = D1 + A2 * c2
    r2 = r1 + A3 * s3
    h2 = h1 + A3 * c3
    r3 = r2 + WRIST_TO_J5 * s4
    h3 = h2 + WRIST_TO_J5 * c4
    r4 = r2 + D5 * s4
    h4 = h2 + D5 * c4
    pts[cfg, i, 0, 0], pts[cfg, i, 1, 0], pts[cfg, i, 2, 0] = MOUNT_X + A1 * c1, A1 * s1, MOUNT_Z + D1
    pts[cfg, i, 0, 1], pts[cfg, i, 1, 1], pts[cfg, i, 2, 1] = MOUNT_X + r1 * c1, r1 * s1, MOUNT_Z + h1
    pts[cfg, i, 0, 2], pts[cfg, i, 1, 2], pts[cfg, i, 2, 2] = MOUNT_X + r2 * c1, r2 * s1, MOUNT_Z + h2
    pts[cfg, i, 0, 3], pts[cfg, i, 1, 3], pts[cfg, i, 2, 3] = MOUNT_X + r3 * c1, r3 * s1, MOUNT_Z + h3
    pts[cfg, i, 0, 4], pts[cfg, i, 1, 4], pts[cfg, i, 2, 4] = MOUNT_X + r4 * c1, r4 * s1, MOUNT_Z + h4


@njit
def _copy_current(pts, i):
    """``pts[CUR, i]`` into ``pts[PROP, i]``: robot ``i`` keeps its arm."""
    for c in range(3):
        for k in range(5):
            pts[1, i, c, k] = pts[0, i, c, k]


@njit
def _to_world(bx, by, c, s, arm, world, cfg, i):
    """``_to_world``: base-frame points ``arm[cfg, i]`` of a robot at ``(bx, by)`` with heading
    (cos, sin) ``(c, s)`` into ``world[cfg, i]``."""
    for k in range(5):
        x, y = arm[cfg, i, 0, k], arm[cfg, i, 1, k]
        world[cfg, i, 0, k] = bx + c * x - s * y
        world[cfg, i, 1, k] = by + s * x + c * y
        world[cfg, i, 2, k] = arm[cfg, i, 2, k]


@njit
def _arm_hits_other(world, cfg, i, ox, oy, c, s):
    """``_arm_hits_other``: the world arm points ``world[cfg, i]`` inside the chassis or arm column
    of the robot at ``(ox, oy)`` with heading (cos, sin) ``(c, s)``, both grown by the link radius."""
    for k in range(5):
        z = world[cfg, i, 2, k]
        dx, dy = world[cfg, i, 0, k] - ox, world[cfg, i, 1, k] - oy
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        if z < _OWN_BOX_TOP and abs(lx) < _OWN_BOX_X and abs(ly) < _OWN_BOX_Y:
            return True
        mx = lx - MOUNT_X
        if z < _OTHER_COLUMN_TOP and mx * mx + ly * ly < _COLUMN_R2:
            return True
    return False


@njit
def _bases_overlap(x0, y0, c0, s0, x1, y1, c1, s1):
    """``base_separation(...) < 0``: the separating-axis test of the two chassis rectangles."""
    dx, dy = x1 - x0, y1 - y0
    cd = abs(c0 * c1 + s0 * s1)
    sd = abs(s1 * c0 - c1 * s0)
    hx, hy = CHASSIS_HALF_X, CHASSIS_HALF_Y
    rx = hx + hx * cd + hy * sd
    ry = hy + hx * sd + hy * cd
    gap = abs(dx * c0 + dy * s0) - rx
    gap = max(gap, abs(-dx * s0 + dy * c0) - ry)
    gap = max(gap, abs(dx * c1 + dy * s1) - rx)
    gap = max(gap, abs(-dx * s1 + dy * c1) - ry)
    return gap < 0.0


@njit
def _pair_collision(world, x0, y0, cfg0, x1, y1, cfg1, c0, s0, c1, s1):
    """``_pair_collision`` of robot_0 at ``(x0, y0)`` in configuration ``cfg0`` and robot_1 at
    ``(x1, y1)`` in ``cfg1`` (headings (cos, sin) ``(c0, s0)``, ``(c1, s1)``)."""
    return (_bases_overlap(x0, y0, c0, s0, x1, y1, c1, s1)
            or _arm_hits_other(world, cfg0, 0, x1, y1, c1, s1)
            or _arm_hits_other(world, cfg1, 1, x0, y0, c0, s0))


@njit
def dynamics(states, actions, base_dirs, arm_dirs, arena_half_size, max_step, base_weight, ee_weight,
             desired_base_distance, base_scale, ee_scale, handover_distance, base_tolerance,
             next_states, rewards, success):
    """``YoubotHandoverScenario._dynamics_numpy`` over C-contiguous ``states`` ``(B, 16)`` and
    ``actions`` ``(B, 2)`` int64, into ``next_states``, ``rewards``, ``success``.
    ``base_tolerance`` is ``inf`` for ``success_base_tolerance=None``."""
    cur = np.empty((2, 8))  # the robots' current and proposed rows
    prop = np.empty((2, 8))
    arm = np.empty((2, 2, 3, 5))  # [current / proposed, robot, x y z, point]: base-frame arm points
    world = np.empty((2, 2, 3, 5))  # the same in the world frame
    cos_yaw = np.empty(2)
    sin_yaw = np.empty(2)
    moved = np.zeros(2, dtype=np.bool_)
    for b in range(states.shape[0]):
        for i in range(2):
            for j in range(8):
                cur[i, j] = states[b, 8 * i + j]
                prop[i, j] = cur[i, j]
            c, s = math.cos(cur[i, 2]), math.sin(cur[i, 2])
            cos_yaw[i], sin_yaw[i] = c, s
            a = actions[b, i]
            if a < 0 or a >= N_ARM_ACTIONS + 4:
                raise ValueError("YoubotHandover actions must be in [0, 10)")
            moved[i] = False
            if a >= N_ARM_ACTIONS:
                dx, dy = base_dirs[a - N_ARM_ACTIONS, 0], base_dirs[a - N_ARM_ACTIONS, 1]
                nx = cur[i, 0] + c * dx - s * dy
                ny = cur[i, 1] + s * dx + c * dy
                if abs(nx) <= arena_half_size and abs(ny) <= arena_half_size:
                    prop[i, 0], prop[i, 1] = nx, ny
                    moved[i] = True
                q1, q2 = cur[i, 3], cur[i, 4]
                t3 = q2 + cur[i, 5]
                t4 = t3 + cur[i, 6]
                _arm_points(math.cos(q1), math.sin(q1), math.sin(q2), math.cos(q2), math.sin(t3), math.cos(t3),
                            math.sin(t4), math.cos(t4), arm, CUR, i)
                _copy_current(arm, i)  # the arm does not move
            else:
                q1c, q2c, q3c, q4c = cur[i, 3], cur[i, 4], cur[i, 5], cur[i, 6]
                t3 = q2c + q3c
                t4 = t3 + q4c
                c1c, s1c = math.cos(q1c), math.sin(q1c)
                s2, c2, s3, c3, s4, c4 = (math.sin(q2c), math.cos(q2c), math.sin(t3), math.cos(t3),
                                          math.sin(t4), math.cos(t4))
                _arm_points(c1c, s1c, s2, c2, s3, c3, s4, c4, arm, CUR, i)
                # the target: ee_base(q) + the action's direction
                r = A1 + A2 * s2 + A3 * s3 + D5 * s4
                tx = MOUNT_X + r * c1c + arm_dirs[a, 0]
                ty = r * s1c + arm_dirs[a, 1]
                tz = MOUNT_Z + D1 + A2 * c2 + A3 * c3 + D5 * c4 + arm_dirs[a, 2]
                ok, q1, q2, q3, q4, c1, s1, s2n, c2n = solve_arm_step(
                    q1c, q2c, q3c, q4c, s2, c2, s3, c3, s4, c4, c1c, s1c, tx, ty, tz, max_step)
                if ok:
                    prop[i, 3], prop[i, 4], prop[i, 5], prop[i, 6] = q1, q2, q3, q4
                    moved[i] = True
                    t3 = q2 + q3
                    t4 = t3 + q4
                    _arm_points(c1, s1, s2n, c2n, math.sin(t3), math.cos(t3), math.sin(t4), math.cos(t4), arm,
                                PROP, i)
                else:
                    _copy_current(arm, i)
            _to_world(prop[i, 0], prop[i, 1], c, s, arm, world, PROP, i)
            _to_world(cur[i, 0], cur[i, 1], c, s, arm, world, CUR, i)

        c0, s0, c1, s1 = cos_yaw[0], sin_yaw[0], cos_yaw[1], sin_yaw[1]
        hit = _pair_collision(world, prop[0, 0], prop[0, 1], PROP, prop[1, 0], prop[1, 1], PROP, c0, s0, c1, s1)
        accept0 = moved[0] and not hit
        accept1 = moved[1] and not hit
        if hit and (moved[0] or moved[1]):  # rare: decide who may move alone
            only0 = _pair_collision(world, prop[0, 0], prop[0, 1], PROP, cur[1, 0], cur[1, 1], CUR, c0, s0, c1, s1)
            only1 = _pair_collision(world, cur[0, 0], cur[0, 1], CUR, prop[1, 0], prop[1, 1], PROP, c0, s0, c1, s1)
            accept0 = moved[0] and not only0 and only1
            accept1 = moved[1] and not only1 and only0
        for j in range(8):
            next_states[b, j] = prop[0, j] if accept0 else cur[0, j]
            next_states[b, 8 + j] = prop[1, j] if accept1 else cur[1, j]
        e = PROP if accept0 else CUR
        f = PROP if accept1 else CUR
        d_base = math.hypot(next_states[b, 8] - next_states[b, 0], next_states[b, 9] - next_states[b, 1])
        ex = world[f, 1, 0, 4] - world[e, 0, 0, 4]
        ey = world[f, 1, 1, 4] - world[e, 0, 1, 4]
        ez = world[f, 1, 2, 4] - world[e, 0, 2, 4]
        d_ee = math.sqrt(ex * ex + ey * ey + ez * ez)
        base_term = 1.0 / (1.0 + abs(d_base - desired_base_distance) / base_scale)
        rewards[b] = base_weight * base_term + ee_weight / (1.0 + d_ee / ee_scale)
        success[b] = d_ee <= handover_distance and abs(d_base - desired_base_distance) <= base_tolerance


@njit
def features(states, out):
    """``YoubotHandoverScenario._features_numpy`` of C-contiguous ``states`` ``(B, 16)`` into
    ``out`` ``(B, 5)``: relative base position and relative grasp point (``ee_base`` in the world)."""
    ee = np.empty((2, 3))
    for b in range(states.shape[0]):
        for i in range(2):
            o = 8 * i
            q1, q2 = states[b, o + 3], states[b, o + 4]
            t3 = q2 + states[b, o + 5]
            t4 = t3 + states[b, o + 6]
            r = A1 + A2 * math.sin(q2) + A3 * math.sin(t3) + D5 * math.sin(t4)
            x, y = MOUNT_X + r * math.cos(q1), r * math.sin(q1)
            c, s = math.cos(states[b, o + 2]), math.sin(states[b, o + 2])
            ee[i, 0] = states[b, o] + c * x - s * y
            ee[i, 1] = states[b, o + 1] + s * x + c * y
            ee[i, 2] = MOUNT_Z + D1 + A2 * math.cos(q2) + A3 * math.cos(t3) + D5 * math.cos(t4)
        out[b, 0] = states[b, 8] - states[b, 0]
        out[b, 1] = states[b, 9] - states[b, 1]
        for k in range(3):
            out[b, 2 + k] = ee[1, k] - ee[0, k]


# ---------------------------------------------------------------------------------------- the game kernel
class YoubotHandoverParams(NamedTuple):
    """The hand-over's constants as its compiled kernel reads them (``YoubotHandoverScenario.compiled_kernel``)."""

    base_dirs: np.ndarray
    arm_dirs: np.ndarray
    arena_half_size: float
    max_step: float
    base_weight: float
    ee_weight: float
    desired_base_distance: float
    base_scale: float
    ee_scale: float
    handover_distance: float
    base_tolerance: float  #: inf for success_base_tolerance=None


@njit
def _kernel_step(params, states, actions, out, reward, success):
    p = params
    dynamics(states, actions, p.base_dirs, p.arm_dirs, p.arena_half_size, p.max_step, p.base_weight, p.ee_weight,
             p.desired_base_distance, p.base_scale, p.ee_scale, p.handover_distance, p.base_tolerance, out, reward,
             success)


@njit
def _kernel_features(params, states):
    out = np.empty((states.shape[0], 5))
    features(states, out)
    return out


#: the hand-over's kernel (the scenario's ``compiled_kernel`` fills in the constants); its agents
#: see the team's 5 features
KERNEL = GameKernel(YoubotHandoverParams(np.zeros((4, 2)), np.zeros((6, 3)), *([1.0] * 9)), _kernel_step,
                    _kernel_features, team_view)
if dynamics.compiled:
    register_kernel(KERNEL)
