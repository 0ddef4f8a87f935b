"""YoubotHandover's dynamics and features compiled with numba: the numpy model of
:mod:`qcp_envs.scenarios.youbot_handover` (``_dynamics_numpy``, ``solve_arm_step`` and
``_features_numpy``, the single source of truth) written as one loop over states, formula for
formula and in numpy's order of operations, so that it gives the same results to rounding: numba
calls the C library's ``sin`` / ``acos`` / ``atan2``, numpy may use its own SIMD versions (on
AVX-512 machines its ``arccos`` and ``arctan2`` differ in the last bit), so next states differ by
up to about 1e-14. tests/test_youbot_dynamics.py checks them equal to 1e-12 on every rule of the
model; the numpy model is what is checked against pybullet.

What is faster than in numpy beyond the loop itself:

* **IK candidates are pruned exactly.** The numpy model evaluates all 18 pitch candidates on both
  elbow branches and takes the feasible one of least cost ``sum(dq**2)``. Here each candidate is
  first bounded from below, and skipped when the bound already exceeds the best cost found: the
  pitch change ``o`` of a candidate is the sum of the changes of q2, q3, q4 (modulo 2 pi), so
  ``cost >= dq1**2 + dist(o, 2 pi Z)**2 / 3`` before anything is computed, and once q3 is known
  (one ``acos``) ``cost >= dq1**2 + dq3**2 + dist(o - dq3, 2 pi Z)**2 / 2``. A skipped candidate
  has a cost above the best (the bound keeps a margin of 1e-9 for rounding), so the minimum and
  its tie-breaking (the first candidate in the numpy order) are those of the numpy model.
  Measured on random walks: about 2 of the 36 candidates are evaluated in full per arm step.
* Checks that rule out a whole arm step (q1 outside its limits or moving too far, the target
  inside the floor or the own body) end it before any candidate.
* Forward kinematics of a robot is computed once per configuration: the arm points of a base
  move are those of the current joints in a moved frame, and the current configuration of a
  robot that moves is only needed when its move is blocked.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from qcp_envs.scenarios.youbot_handover import (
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
#: slack of the candidate lower bounds (cost units, rad^2) against rounding: a candidate is
#: skipped only when its bound exceeds the best cost by more than this
_BOUND_MARGIN = 1e-9


@njit(cache=True)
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


@njit(cache=True)
def _dist_2pi(angle):
    """Distance of ``angle`` to the nearest multiple of 2 pi (no remainder for |angle| <= pi)."""
    a = abs(angle)
    return a if a <= _PI else abs(_wrap(angle))


@njit(cache=True)
def _hits_own_box(x, y, z):
    """Below the floor clearance or inside the own chassis grown by the link radius."""
    return z < MIN_ARM_HEIGHT or (z < _OWN_BOX_TOP and abs(x) < _OWN_BOX_X and abs(y) < _OWN_BOX_Y)


@njit(cache=True)
def _in_own_column(x, y, z):
    mx = x - MOUNT_X
    return z < _OWN_COLUMN_TOP and mx * mx + y * y < _COLUMN_R2


@njit(cache=True)
def solve_arm_step(q1c, q2c, q3c, q4c, s2, c2, s3_, c3_, s4, c4, c1c, s1c, tx, ty, tz, max_step, out):
    """One row of ``YoubotHandoverScenario.solve_arm_step``: joints ``q1c..q4c`` (with the sines
    and cosines of q1, q2, q2 + q3, q2 + q3 + q4 the caller has already computed), base-frame
    target ``(tx, ty, tz)``. Writes q1..q4 of the solution and cos q1, sin q1, sin q2, cos q2 (for
    its forward kinematics) into ``out`` and returns True, or returns False (infeasible)."""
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
        return False
    z_ee = MOUNT_Z + h_t
    if _hits_own_box(tx, ty, z_ee) or _in_own_column(tx, ty, z_ee):
        return False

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
    stretch = _wrap(math.atan2(r_t - A1, h_t - D1) - t4)

    c1, s1 = math.cos(q1), math.sin(q1)
    d1_sq = d1 * d1
    best = math.inf
    for k in range(_N_PITCH):
        if k == 0:
            off = dphi
        elif k == 2:
            off = stretch
        elif k == 3:
            off = 0.5 * stretch
        else:
            off = _OFFSETS[k]
        bound = _dist_2pi(off)
        if d1_sq + bound * bound / 3.0 - _BOUND_MARGIN > best:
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
            if d1_sq + d3 * d3 + bound * bound / 2.0 - _BOUND_MARGIN > best:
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
            s2n, c2n = math.sin(q2), math.cos(q2)
            r_el = A1 + A2 * s2n
            if _hits_own_box(MOUNT_X + r_el * c1, r_el * s1, _ELBOW_Z0 + A2 * c2n):
                continue
            cost = d1 * d1 + d2 * d2 + d3 * d3 + d4 * d4
            if cost < best:  # strict: the first of equal candidates, as numpy's argmin
                best = cost
                out[0], out[1], out[2], out[3] = q1, q2, q3, q4
                out[4], out[5], out[6], out[7] = c1, s1, s2n, c2n
    return best < math.inf


@njit(cache=True)
def _arm_points(c1, s1, s2, c2, s3, c3, s4, c4, pts):
    """``arm_points_base`` of one configuration into ``pts[0:3, :]`` (x, y, z of the 5 points)."""
    r0, h0 = A1, D1
    r1 = A1 + A2 * s2
    h1 = D1 + A2 * c2
    r2 = r1 + A3 * s3
    h2 = h1 + A3 * c3
    r3 = r2 + WRIST_TO_J5 * s4
    h3 = h2 + WRIST_TO_J5 * c4
    r4 = r2 + D5 * s4
    h4 = h2 + D5 * c4
    pts[0, 0], pts[1, 0], pts[2, 0] = MOUNT_X + r0 * c1, r0 * s1, MOUNT_Z + h0
    pts[0, 1], pts[1, 1], pts[2, 1] = MOUNT_X + r1 * c1, r1 * s1, MOUNT_Z + h1
    pts[0, 2], pts[1, 2], pts[2, 2] = MOUNT_X + r2 * c1, r2 * s1, MOUNT_Z + h2
    pts[0, 3], pts[1, 3], pts[2, 3] = MOUNT_X + r3 * c1, r3 * s1, MOUNT_Z + h3
    pts[0, 4], pts[1, 4], pts[2, 4] = MOUNT_X + r4 * c1, r4 * s1, MOUNT_Z + h4


@njit(cache=True)
def _arm_points_of(q1, q2, q3, q4, pts):
    t3 = q2 + q3
    t4 = t3 + q4
    _arm_points(math.cos(q1), math.sin(q1), math.sin(q2), math.cos(q2), math.sin(t3), math.cos(t3),
                math.sin(t4), math.cos(t4), pts)


@njit(cache=True)
def _to_world(bx, by, c, s, base_pts, world):
    """``_to_world``: base-frame points ``base_pts`` of a robot at ``(bx, by)``, heading (cos, sin)
    ``(c, s)``, into ``world`` (x, y, z)."""
    for k in range(5):
        x, y = base_pts[0, k], base_pts[1, k]
        world[0, k] = bx + c * x - s * y
        world[1, k] = by + s * x + c * y
        world[2, k] = base_pts[2, k]


@njit(cache=True)
def _arm_hits_other(world, ox, oy, c, s):
    """``_arm_hits_other``: world arm points inside the chassis or arm column of the robot at
    ``(ox, oy)`` with heading (cos, sin) ``(c, s)``, both grown by the link radius."""
    for k in range(5):
        z = world[2, k]
        dx, dy = world[0, k] - ox, world[1, k] - oy
        lx, ly = c * dx + s * dy, -s * dx + c * dy
        if z < _OWN_BOX_TOP and abs(lx) < _OWN_BOX_X and abs(ly) < _OWN_BOX_Y:
            return True
        mx = lx - MOUNT_X
        if z < _OTHER_COLUMN_TOP and mx * mx + ly * ly < _COLUMN_R2:
            return True
    return False


@njit(cache=True)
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


@njit(cache=True)
def _pair_collision(x0, y0, w0, x1, y1, w1, cos_yaw, sin_yaw):
    """``_pair_collision`` of robot_0 at ``(x0, y0)`` with world arm points ``w0`` and robot_1."""
    return (_bases_overlap(x0, y0, cos_yaw[0], sin_yaw[0], x1, y1, cos_yaw[1], sin_yaw[1])
            or _arm_hits_other(w0, x1, y1, cos_yaw[1], sin_yaw[1])
            or _arm_hits_other(w1, x0, y0, cos_yaw[0], sin_yaw[0]))


@njit(cache=True)
def dynamics(states, actions, base_dirs, arm_dirs, arena_half_size, max_step, base_weight, ee_weight,
             desired_base_distance, base_scale, ee_scale, handover_distance, base_tolerance,
             next_states, rewards, success):
    """``YoubotHandoverScenario._dynamics_numpy`` over C-contiguous ``states`` ``(B, 16)`` and
    ``actions`` ``(B, 2)`` int64, into ``next_states``, ``rewards``, ``success``.
    ``base_tolerance`` is ``inf`` for ``success_base_tolerance=None``."""
    n = states.shape[0]
    cur = np.empty((2, 8))
    prop = np.empty((2, 8))
    arm_base = np.empty((2, 2, 3, 5))  # [current / proposed, robot]: base-frame arm points
    world = np.empty((2, 2, 3, 5))  # [current / proposed, robot]: world arm points
    cos_yaw = np.empty(2)
    sin_yaw = np.empty(2)
    moved = np.zeros(2, dtype=np.bool_)
    accept = np.zeros(2, dtype=np.bool_)
    q_new = np.empty(8)
    for b in range(n):
        for i in range(2):
            for j in range(8):
                cur[i, j] = states[b, 8 * i + j]
                prop[i, j] = cur[i, j]
            cos_yaw[i], sin_yaw[i] = math.cos(cur[i, 2]), math.sin(cur[i, 2])
            a = actions[b, i]
            if a < 0 or a >= N_ARM_ACTIONS + 4:
                raise ValueError("YoubotHandover actions must be in [0, 10)")
            moved[i] = False
            if a >= N_ARM_ACTIONS:
                dx, dy = base_dirs[a - N_ARM_ACTIONS, 0], base_dirs[a - N_ARM_ACTIONS, 1]
                nx = cur[i, 0] + cos_yaw[i] * dx - sin_yaw[i] * dy
                ny = cur[i, 1] + sin_yaw[i] * dx + cos_yaw[i] * dy
                if abs(nx) <= arena_half_size and abs(ny) <= arena_half_size:
                    prop[i, 0], prop[i, 1] = nx, ny
                    moved[i] = True
                # the arm does not move: one set of base-frame points for both configurations
                _arm_points_of(cur[i, 3], cur[i, 4], cur[i, 5], cur[i, 6], arm_base[0, i])
                arm_base[1, i] = arm_base[0, i]
            else:
                q1c, q2c, q3c, q4c = cur[i, 3], cur[i, 4], cur[i, 5], cur[i, 6]
                t3 = q2c + q3c
                t4 = t3 + q4c
                c1c, s1c = math.cos(q1c), math.sin(q1c)
                s2, c2, s3, c3, s4, c4 = (math.sin(q2c), math.cos(q2c), math.sin(t3), math.cos(t3),
                                          math.sin(t4), math.cos(t4))
                _arm_points(c1c, s1c, s2, c2, s3, c3, s4, c4, arm_base[0, i])
                # the target: ee_base(q) + the action's direction
                r = A1 + A2 * s2 + A3 * s3 + D5 * s4
                tx = MOUNT_X + r * c1c + arm_dirs[a, 0]
                ty = r * s1c + arm_dirs[a, 1]
                tz = MOUNT_Z + D1 + A2 * c2 + A3 * c3 + D5 * c4 + arm_dirs[a, 2]
                if solve_arm_step(q1c, q2c, q3c, q4c, s2, c2, s3, c3, s4, c4, c1c, s1c, tx, ty, tz, max_step,
                                  q_new):
                    for j in range(4):
                        prop[i, 3 + j] = q_new[j]
                    moved[i] = True
                    t3 = q_new[1] + q_new[2]
                    t4 = t3 + q_new[3]
                    _arm_points(q_new[4], q_new[5], q_new[6], q_new[7], math.sin(t3), math.cos(t3), math.sin(t4),
                                math.cos(t4), arm_base[1, i])
                else:
                    arm_base[1, i] = arm_base[0, i]
            _to_world(prop[i, 0], prop[i, 1], cos_yaw[i], sin_yaw[i], arm_base[1, i], world[1, i])
            if moved[i]:
                _to_world(cur[i, 0], cur[i, 1], cos_yaw[i], sin_yaw[i], arm_base[0, i], world[0, i])
            else:
                world[0, i] = world[1, i]

        hit = _pair_collision(prop[0, 0], prop[0, 1], world[1, 0], prop[1, 0], prop[1, 1], world[1, 1],
                              cos_yaw, sin_yaw)
        accept[0] = moved[0] and not hit
        accept[1] = moved[1] and not hit
        if hit and (moved[0] or moved[1]):  # rare: decide who may move alone
            only0 = _pair_collision(prop[0, 0], prop[0, 1], world[1, 0], cur[1, 0], cur[1, 1], world[0, 1],
                                    cos_yaw, sin_yaw)
            only1 = _pair_collision(cur[0, 0], cur[0, 1], world[0, 0], prop[1, 0], prop[1, 1], world[1, 1],
                                    cos_yaw, sin_yaw)
            accept[0] = moved[0] and not only0 and only1
            accept[1] = moved[1] and not only1 and only0
        for i in range(2):
            src = prop if accept[i] else cur
            for j in range(8):
                next_states[b, 8 * i + j] = src[i, j]
        e = 1 if accept[0] else 0
        f = 1 if accept[1] else 0
        d_base = math.hypot(next_states[b, 8] - next_states[b, 0], next_states[b, 9] - next_states[b, 1])
        ex = world[f, 1, 0, 4] - world[e, 0, 0, 4]
        ey = world[f, 1, 1, 4] - world[e, 0, 1, 4]
        ez = world[f, 1, 2, 4] - world[e, 0, 2, 4]
        d_ee = math.sqrt(ex * ex + ey * ey + ez * ez)
        base_term = 1.0 / (1.0 + abs(d_base - desired_base_distance) / base_scale)
        rewards[b] = base_weight * base_term + ee_weight / (1.0 + d_ee / ee_scale)
        success[b] = d_ee <= handover_distance and abs(d_base - desired_base_distance) <= base_tolerance


@njit(cache=True)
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
