"""The youBot's geometry and action set, shared by the numpy model (youbot_handover.py) and its
compiled kernel (_youbot_kernel.py), which both import it: no module imports the other for them."""

from __future__ import annotations

import numpy as np

# ---------------------------------------------------------------------------- robot geometry
# All numbers mirror qcp_envs/assets/youbot.urdf (the tests check the two agree through pybullet).
CHASSIS_HALF_X = 0.570 / 2  #: half length of the chassis box (m)
CHASSIS_HALF_Y = 0.360 / 2  #: half width of the chassis box (m)
CHASSIS_BOTTOM = 0.035  #: chassis box spans z in [0.035, 0.135] (wheels of radius 0.0475 below it)
CHASSIS_TOP = 0.135
WHEEL_RADIUS = 0.0475
MOUNT_X, MOUNT_Z = 0.143, CHASSIS_TOP  #: foot of the joint-1 axis in the base frame (y = 0)
D1, A1, A2, A3, D5 = 0.147, 0.033, 0.155, 0.135, 0.218  #: arm DH lengths (m)
WRIST_TO_J5 = 0.080  #: joint 4 to joint 5 (roll) along the last link; joint 5 to grasp point 0.138
COLUMN_RADIUS = 0.05  #: arm column (links 0-1) radius around the joint-1 axis
COLUMN_TOP = CHASSIS_TOP + D1 + 0.04  #: top of the joint-2 housing
ARM_RADIUS = 0.03  #: half thickness of the arm links, used as collision margin for arm points
MIN_ARM_HEIGHT = 0.03  #: lowest allowed height of any checked arm point (floor clearance)
FINGER_OPENING = 0.0115  #: prismatic finger travel (rendering only: the gripper is shown open)

JOINT_LOWER = np.deg2rad([-169.0, -65.0, -151.0, -102.5, -167.5])
JOINT_UPPER = np.deg2rad([169.0, 90.0, 146.0, 102.5, 167.5])
JOINT_NAMES = ("arm_joint_1", "arm_joint_2", "arm_joint_3", "arm_joint_4", "arm_joint_5")
#: the kinematic points returned by :meth:`YoubotHandoverScenario.kinematic_points`, and the URDF
#: links whose frame origin is that point.
KINEMATIC_POINTS = ("joint_2", "joint_3", "joint_4", "joint_5", "ee")
KINEMATIC_LINKS = ("arm_link_2", "arm_link_3", "arm_link_4", "arm_link_5", "ee_link")

ROBOT_DIM = 8  #: x, y, yaw, q1..q5
N_ROBOTS = 2

ACTION_NAMES = (
    "arm-up", "arm-down", "arm-forward", "arm-backward", "arm-right", "arm-left",
    "base-forward", "base-backward", "base-left", "base-right",
)
N_ARM_ACTIONS = 6
#: unit Cartesian directions (base frame) of the six arm actions
ARM_DIRECTIONS = np.array(
    [[0, 0, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, -1, 0], [0, 1, 0]], dtype=np.float64
)
#: unit planar directions (base frame) of the four base actions
BASE_DIRECTIONS = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], dtype=np.float64)
#: IK pitch candidates, as changes of the last-link pitch (rad): slot 0 the damped-least-squares
#: prediction of the minimal joint step, slot 2 the arm stretched towards the target (the only
#: solutions at the edge of the workspace), slot 3 half-way to it (slots 0, 2, 3 are filled per
#: row), then the pitch held and fixed changes used near joint limits and collisions.
PITCH_OFFSETS = np.array([0.0, 0.0, 0.0, 0.0, -0.05, 0.05, -0.1, 0.1, -0.15, 0.15, -0.2, 0.2,
                          -0.3, 0.3, -0.4, 0.4, -0.5, 0.5])
DLS_DAMPING = 0.02  #: lambda of the damped-least-squares pitch prediction (m)

ROBOT_COLOURS = ((0.86, 0.20, 0.18, 1.0), (0.15, 0.55, 0.82, 1.0))
