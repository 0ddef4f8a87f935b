<?xml version="1.0"?>
<!--
  youbot.urdf: a KUKA youBot-like mobile manipulator built from primitive shapes for qcp-bench.

  Written from scratch from the published dimensions (no file of the GPL youBot description was
  used): base 0.570 x 0.360 x 0.100 m, wheel radius 0.0475 m; arm DH d1 0.147, a1 0.033,
  a2 0.155, a3 0.135, d5 0.218 m; joint ranges (deg) j1 +-169, j2 +90/-65, j3 +146/-151,
  j4 +-102.5, j5 +-167.5; two prismatic fingers 0-0.0115 m.  See README.md in this folder.

  Frames: base_link sits on the floor under the chassis centre (x forward, y left, z up).
  The arm is mounted on the chassis top 0.143 m in front of the centre.  All-zero joint angles is
  the "candle" pose (arm straight up); positive j2/j3/j4 lean the arm towards +x of the arm plane.
  ee_link is the grasp point between the fingers, d5 = 0.218 m beyond the joint-4 axis.
  The numpy kinematics in qcp_envs/scenarios/youbot_handover.py mirror these numbers exactly
  (checked by tests/test_youbot_handover.py against pybullet).
-->
<robot name="qcp_youbot">
  <material name="chassis"><color rgba="0.95 0.60 0.10 1"/></material>
  <material name="wheel"><color rgba="0.15 0.15 0.15 1"/></material>
  <material name="arm"><color rgba="0.92 0.92 0.92 1"/></material>
  <material name="joint"><color rgba="0.25 0.25 0.28 1"/></material>
  <material name="finger"><color rgba="0.10 0.10 0.10 1"/></material>

  <!-- ============================== mobile base ============================== -->
  <link name="base_link">
    <visual>
      <origin xyz="0 0 0.085" rpy="0 0 0"/>
      <geometry><box size="0.570 0.360 0.100"/></geometry>
      <material name="chassis"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.085" rpy="0 0 0"/>
      <geometry><box size="0.570 0.360 0.100"/></geometry>
    </collision>
    <inertial>
      <origin xyz="0 0 0.085" rpy="0 0 0"/>
      <mass value="20.0"/>
      <inertia ixx="0.233" ixy="0" ixz="0" iyy="0.558" iyz="0" izz="0.757"/>
    </inertial>
  </link>

  <!-- four (mecanum) wheels, radius 0.0475 m, inside the 0.570 x 0.360 footprint -->
  <link name="wheel_front_left">
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.0475" length="0.05"/></geometry>
      <material name="wheel"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.0475" length="0.05"/></geometry>
    </collision>
    <inertial><mass value="0.4"/><inertia ixx="0.0003" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.0003"/></inertial>
  </link>
  <joint name="wheel_joint_front_left" type="fixed">
    <parent link="base_link"/><child link="wheel_front_left"/>
    <origin xyz="0.228 0.155 0.0475" rpy="0 0 0"/>
  </joint>
  <link name="wheel_front_right">
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.0475" length="0.05"/></geometry>
      <material name="wheel"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.0475" length="0.05"/></geometry>
    </collision>
    <inertial><mass value="0.4"/><inertia ixx="0.0003" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.0003"/></inertial>
  </link>
  <joint name="wheel_joint_front_right" type="fixed">
    <parent link="base_link"/><child link="wheel_front_right"/>
    <origin xyz="0.228 -0.155 0.0475" rpy="0 0 0"/>
  </joint>
  <link name="wheel_back_left">
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.0475" length="0.05"/></geometry>
      <material name="wheel"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.0475" length="0.05"/></geometry>
    </collision>
    <inertial><mass value="0.4"/><inertia ixx="0.0003" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.0003"/></inertial>
  </link>
  <joint name="wheel_joint_back_left" type="fixed">
    <parent link="base_link"/><child link="wheel_back_left"/>
    <origin xyz="-0.228 0.155 0.0475" rpy="0 0 0"/>
  </joint>
  <link name="wheel_back_right">
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.0475" length="0.05"/></geometry>
      <material name="wheel"/>
    </visual>
    <collision>
      <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.0475" length="0.05"/></geometry>
    </collision>
    <inertial><mass value="0.4"/><inertia ixx="0.0003" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.0003"/></inertial>
  </link>
  <joint name="wheel_joint_back_right" type="fixed">
    <parent link="base_link"/><child link="wheel_back_right"/>
    <origin xyz="-0.228 -0.155 0.0475" rpy="0 0 0"/>
  </joint>

  <!-- ============================== 5-DOF arm ============================== -->
  <!-- arm_link_0: mounting column on the chassis top (z = 0.135), 0.143 m ahead of the centre -->
  <link name="arm_link_0">
    <visual>
      <origin xyz="0 0 0.035" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.07"/></geometry>
      <material name="joint"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.035" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.07"/></geometry>
    </collision>
    <inertial><origin xyz="0 0 0.035"/><mass value="0.9"/><inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="0.001"/></inertial>
  </link>
  <joint name="arm_mount" type="fixed">
    <parent link="base_link"/><child link="arm_link_0"/>
    <origin xyz="0.143 0 0.135" rpy="0 0 0"/>
  </joint>

  <!-- arm_link_1: turret; joint 2 sits a1 = 0.033 off the joint-1 axis and d1 = 0.147 above the mount -->
  <link name="arm_link_1">
    <visual>
      <origin xyz="0.0 0 0.1085" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.077"/></geometry>
      <material name="arm"/>
    </visual>
    <visual>
      <origin xyz="0.033 0 0.147" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.04" length="0.09"/></geometry>
      <material name="joint"/>
    </visual>
    <collision>
      <origin xyz="0.0 0 0.1085" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.077"/></geometry>
    </collision>
    <inertial><origin xyz="0 0 0.11"/><mass value="1.4"/><inertia ixx="0.003" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.002"/></inertial>
  </link>
  <joint name="arm_joint_1" type="revolute">
    <parent link="arm_link_0"/><child link="arm_link_1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.949606" upper="2.949606" effort="9.5" velocity="1.5"/>
  </joint>

  <!-- arm_link_2: a2 = 0.155 -->
  <link name="arm_link_2">
    <visual>
      <origin xyz="0 0 0.0775" rpy="0 0 0"/>
      <geometry><box size="0.055 0.06 0.155"/></geometry>
      <material name="arm"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.155" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.032" length="0.075"/></geometry>
      <material name="joint"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0775" rpy="0 0 0"/>
      <geometry><box size="0.055 0.06 0.155"/></geometry>
    </collision>
    <inertial><origin xyz="0 0 0.0775"/><mass value="1.2"/><inertia ixx="0.003" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.0006"/></inertial>
  </link>
  <joint name="arm_joint_2" type="revolute">
    <parent link="arm_link_1"/><child link="arm_link_2"/>
    <origin xyz="0.033 0 0.147" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.134464" upper="1.570796" effort="9.5" velocity="1.5"/>
  </joint>

  <!-- arm_link_3: a3 = 0.135 -->
  <link name="arm_link_3">
    <visual>
      <origin xyz="0 0 0.0675" rpy="0 0 0"/>
      <geometry><box size="0.045 0.05 0.135"/></geometry>
      <material name="arm"/>
    </visual>
    <visual>
      <origin xyz="0 0 0.135" rpy="1.5707963 0 0"/>
      <geometry><cylinder radius="0.027" length="0.065"/></geometry>
      <material name="joint"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.0675" rpy="0 0 0"/>
      <geometry><box size="0.045 0.05 0.135"/></geometry>
    </collision>
    <inertial><origin xyz="0 0 0.0675"/><mass value="0.9"/><inertia ixx="0.0015" ixy="0" ixz="0" iyy="0.0015" iyz="0" izz="0.0004"/></inertial>
  </link>
  <joint name="arm_joint_3" type="revolute">
    <parent link="arm_link_2"/><child link="arm_link_3"/>
    <origin xyz="0 0 0.155" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.635447" upper="2.548181" effort="6.0" velocity="1.5"/>
  </joint>

  <!-- arm_link_4: wrist, 0.080 up to the joint-5 (roll) axis -->
  <link name="arm_link_4">
    <visual>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <geometry><box size="0.04 0.045 0.08"/></geometry>
      <material name="arm"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.04" rpy="0 0 0"/>
      <geometry><box size="0.04 0.045 0.08"/></geometry>
    </collision>
    <inertial><origin xyz="0 0 0.04"/><mass value="0.5"/><inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0004" iyz="0" izz="0.0002"/></inertial>
  </link>
  <joint name="arm_joint_4" type="revolute">
    <parent link="arm_link_3"/><child link="arm_link_4"/>
    <origin xyz="0 0 0.135" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.788962" upper="1.788962" effort="2.0" velocity="1.5"/>
  </joint>

  <!-- arm_link_5: gripper palm (rolls about the link axis) -->
  <link name="arm_link_5">
    <visual>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><box size="0.035 0.09 0.06"/></geometry>
      <material name="joint"/>
    </visual>
    <collision>
      <origin xyz="0 0 0.03" rpy="0 0 0"/>
      <geometry><box size="0.035 0.09 0.06"/></geometry>
    </collision>
    <inertial><origin xyz="0 0 0.03"/><mass value="0.25"/><inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.0001" iyz="0" izz="0.0002"/></inertial>
  </link>
  <joint name="arm_joint_5" type="revolute">
    <parent link="arm_link_4"/><child link="arm_link_5"/>
    <origin xyz="0 0 0.08" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.923426" upper="2.923426" effort="1.0" velocity="1.5"/>
  </joint>

  <!-- two prismatic fingers, stroke 0 - 0.0115 m each -->
  <link name="gripper_finger_left">
    <visual>
      <origin xyz="0 0.005 0.045" rpy="0 0 0"/>
      <geometry><box size="0.02 0.01 0.09"/></geometry>
      <material name="finger"/>
    </visual>
    <collision>
      <origin xyz="0 0.005 0.045" rpy="0 0 0"/>
      <geometry><box size="0.02 0.01 0.09"/></geometry>
    </collision>
    <inertial><origin xyz="0 0 0.045"/><mass value="0.02"/><inertia ixx="0.00001" ixy="0" ixz="0" iyy="0.00001" iyz="0" izz="0.00001"/></inertial>
  </link>
  <joint name="gripper_finger_joint_left" type="prismatic">
    <parent link="arm_link_5"/><child link="gripper_finger_left"/>
    <origin xyz="0 0.008 0.06" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="0.0115" effort="1.0" velocity="0.1"/>
  </joint>
  <link name="gripper_finger_right">
    <visual>
      <origin xyz="0 -0.005 0.045" rpy="0 0 0"/>
      <geometry><box size="0.02 0.01 0.09"/></geometry>
      <material name="finger"/>
    </visual>
    <collision>
      <origin xyz="0 -0.005 0.045" rpy="0 0 0"/>
      <geometry><box size="0.02 0.01 0.09"/></geometry>
    </collision>
    <inertial><origin xyz="0 0 0.045"/><mass value="0.02"/><inertia ixx="0.00001" ixy="0" ixz="0" iyy="0.00001" iyz="0" izz="0.00001"/></inertial>
  </link>
  <joint name="gripper_finger_joint_right" type="prismatic">
    <parent link="arm_link_5"/><child link="gripper_finger_right"/>
    <origin xyz="0 -0.008 0.06" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="0" upper="0.0115" effort="1.0" velocity="0.1"/>
  </joint>

  <!-- grasp point: d5 = 0.218 m beyond the joint-4 axis (0.080 + 0.138) -->
  <link name="ee_link">
    <inertial><mass value="0.001"/><inertia ixx="1e-7" ixy="0" ixz="0" iyy="1e-7" iyz="0" izz="1e-7"/></inertial>
  </link>
  <joint name="ee_joint" type="fixed">
    <parent link="arm_link_5"/><child link="ee_link"/>
    <origin xyz="0 0 0.138" rpy="0 0 0"/>
  </joint>
</robot>
