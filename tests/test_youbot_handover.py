"""YoubotHandover: the numpy planning model against pybullet, and the game's rules.

Everything runs the real model (numpy kinematics, pybullet DIRECT for verification/rendering).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from importlib import resources

import numpy as np
import pybullet as p
import pytest

from qcp_envs.scenarios.youbot_handover import (
    ACTION_NAMES,
    ARM_DIRECTIONS,
    BASE_DIRECTIONS,
    JOINT_LOWER,
    JOINT_UPPER,
    MIN_ARM_HEIGHT,
    YoubotHandoverScenario,
    base_separation,
    ee_base,
)

ARM_BACKWARD, ARM_FORWARD, ARM_UP, ARM_DOWN = 3, 2, 0, 1
BASE_FORWARD, BASE_BACKWARD = 6, 7


@pytest.fixture(scope="module")
def scenario():
    sc = YoubotHandoverScenario(slip_prob=0.0)
    yield sc
    sc.close()


def random_walk_states(sc, rng, n, steps):
    """States visited by random joint actions from the initial distribution (varied, valid)."""
    s = sc.sample_initial_states(rng, n)
    out = [s]
    for _ in range(steps):
        s = sc.step_batch(s, rng.integers(0, sc.n_actions, size=(n, 2)), rng).states
        out.append(s)
    return np.concatenate(out)


def ideal_state(base_distance=1.0):
    """Robots facing each other along x, straight arms leaning forward so the grasp points meet."""
    bx = base_distance / 2  # each grasp point must be base_distance / 2 ahead of its base centre
    q2 = math.asin((bx - 0.143 - 0.033) / (0.155 + 0.135 + 0.218))
    return np.array([-bx, 0.0, 0.0, 0.0, q2, 0.0, 0.0, 0.0, bx, 0.0, math.pi, 0.0, q2, 0.0, 0.0, 0.0])


# ---------------------------------------------------------------------------- model vs pybullet
def test_forward_kinematics_matches_pybullet(scenario):
    rng = np.random.default_rng(0)
    states = random_walk_states(scenario, rng, 8, 20)[::7]
    # plus joint configurations drawn over the whole joint box (FK does not care about collisions)
    wild = scenario.sample_initial_states(rng, 20)
    wild.reshape(20, 2, 8)[:, :, 3:] = rng.uniform(JOINT_LOWER, JOINT_UPPER, size=(20, 2, 5))
    wild.reshape(20, 2, 8)[:, :, 2] = rng.uniform(-math.pi, math.pi, size=(20, 2))
    states = np.concatenate([states, wild])
    numpy_points = scenario.kinematic_points(states)
    for state, expected in zip(states, numpy_points):
        np.testing.assert_allclose(scenario.pybullet_kinematic_points(state), expected, atol=2e-6)
    np.testing.assert_allclose(scenario.ee_positions(states), numpy_points[:, :, 4], atol=1e-12)


def test_base_collision_verdict_matches_pybullet(scenario):
    rng = np.random.default_rng(1)
    agree = overlaps = frees = 0
    base = scenario.sample_initial_states(rng, 1)[0]
    for _ in range(400):
        s = base.copy()
        s[0:3] = [rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), rng.uniform(-math.pi, math.pi)]
        s[8:11] = [s[0] + rng.uniform(-0.8, 0.8), s[1] + rng.uniform(-0.8, 0.8), rng.uniform(-math.pi, math.pi)]
        r = s.reshape(2, 8)
        if abs(base_separation(r[:1], r[1:])[0]) < 2e-3:  # too close to the boundary to call
            continue
        numpy_verdict = bool(scenario.bases_overlap(s[None])[0])
        assert numpy_verdict == scenario.pybullet_bases_overlap(s), s
        agree += 1
        overlaps += numpy_verdict
        frees += not numpy_verdict
    assert agree > 350 and overlaps > 50 and frees > 50


def test_arm_in_other_chassis_is_a_pybullet_contact(scenario):
    """One-directional check of the arm-vs-other-base rule: an arm point of robot_0 deep (> 3 cm)
    inside robot_1's chassis box is a real penetration of robot_0's arm geometry in pybullet."""
    rng = np.random.default_rng(14)
    n = 40000
    s = np.zeros((n, 2, 8))
    s[:, 0, 3:] = rng.uniform(JOINT_LOWER, JOINT_UPPER, size=(n, 5))
    ee = ee_base(s[:, 0, 3:])
    s = s[(ee[:, 2] > 0.07) & (ee[:, 2] < 0.10) & (ee[:, 0] > 0.5)]  # low, in front of robot_0
    m = s.shape[0]
    # put robot_1 so that robot_0's grasp point is at a random spot inside its chassis
    yaw = rng.uniform(-math.pi, math.pi, size=m)
    local = np.stack([rng.uniform(-0.25, 0.25, m), rng.uniform(-0.15, 0.15, m)], axis=1)
    ee = ee_base(s[:, 0, 3:])
    s[:, 1, 0] = ee[:, 0] - (np.cos(yaw) * local[:, 0] - np.sin(yaw) * local[:, 1])
    s[:, 1, 1] = ee[:, 1] - (np.sin(yaw) * local[:, 0] + np.cos(yaw) * local[:, 1])
    s[:, 1, 2] = yaw
    s = s.reshape(m, 16)
    s = s[~scenario.bases_overlap(s)]
    pts = scenario.kinematic_points(s)[:, 0, 1:]  # robot_0's elbow, wrist, joint 5, grasp point
    dx, dy = pts[..., 0] - s[:, None, 8], pts[..., 1] - s[:, None, 9]
    c, sn = np.cos(s[:, None, 10]), np.sin(s[:, None, 10])
    lx, ly = c * dx + sn * dy, -sn * dx + c * dy
    deep = ((np.abs(lx) < 0.285 - 0.03) & (np.abs(ly) < 0.18 - 0.03)
            & (pts[..., 2] > 0.035 + 0.03) & (pts[..., 2] < 0.135 - 0.03)).any(axis=1)
    assert deep.sum() >= 10
    assert scenario.in_collision(s[deep]).all()
    for state in s[deep][:25]:
        cid, (b0, b1) = scenario.sync_pybullet(state)
        p.performCollisionDetection(physicsClientId=cid)
        contacts = p.getClosestPoints(b0, b1, distance=0.0, linkIndexB=-1, physicsClientId=cid)
        assert any(pt[8] < 0 and pt[3] >= 0 for pt in contacts)  # an arm link of robot_0 penetrates


# ---------------------------------------------------------------------------- actions
@pytest.mark.parametrize("robot", [0, 1])
def test_arm_actions_move_grasp_point_in_base_frame(scenario, robot):
    rng = np.random.default_rng(2 + robot)
    states = scenario.sample_initial_states(rng, 400)
    other = 1 - robot
    for k in range(6):
        actions = np.zeros((400, 2), dtype=np.int64)
        actions[:, robot] = k
        actions[:, other] = BASE_BACKWARD  # moving away never collides
        nxt, _, _ = scenario.dynamics(states, actions)
        sl = slice(8 * robot + 3, 8 * robot + 8)
        moved = np.any(nxt[:, sl] != states[:, sl], axis=1)
        assert moved.mean() > 0.8, (ACTION_NAMES[k], moved.mean())
        delta = ee_base(nxt[moved, sl]) - ee_base(states[moved, sl])
        np.testing.assert_allclose(delta, np.broadcast_to(ARM_DIRECTIONS[k] * scenario.ee_step, delta.shape),
                                   atol=1e-9)
        # the base, the heading and the wrist roll do not move with an arm action
        np.testing.assert_array_equal(nxt[:, 8 * robot:8 * robot + 3], states[:, 8 * robot:8 * robot + 3])
        np.testing.assert_array_equal(nxt[:, 8 * robot + 7], states[:, 8 * robot + 7])


@pytest.mark.parametrize("robot", [0, 1])
def test_base_actions_translate_in_base_frame(robot):
    sc = YoubotHandoverScenario(slip_prob=0.0, initial_distance=(1.8, 1.8))  # far apart: nothing blocks
    rng = np.random.default_rng(4)
    states = sc.sample_initial_states(rng, 100)
    for k in range(4):
        actions = np.full((100, 2), ARM_UP)
        actions[:, robot] = 6 + k
        nxt, _, _ = sc.dynamics(states, actions)
        b0, b1 = states[:, 8 * robot:8 * robot + 3], nxt[:, 8 * robot:8 * robot + 3]
        d = b1[:, :2] - b0[:, :2]
        c, s = np.cos(b0[:, 2]), np.sin(b0[:, 2])
        local = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)
        np.testing.assert_allclose(local, np.broadcast_to(BASE_DIRECTIONS[k] * sc.base_step, local.shape), atol=1e-12)
        np.testing.assert_array_equal(b1[:, 2], b0[:, 2])  # no rotation
        np.testing.assert_array_equal(nxt[:, 8 * robot + 3:8 * robot + 8], states[:, 8 * robot + 3:8 * robot + 8])


def test_random_walks_respect_joint_limits_and_collisions(scenario):
    rng = np.random.default_rng(5)
    sc = YoubotHandoverScenario(slip_prob=0.05)
    s = sc.sample_initial_states(rng, 256)
    yaw_q5 = s[:, [2, 7, 10, 15]].copy()
    for _ in range(300):
        s = sc.step_batch(s, rng.integers(0, 10, size=(256, 2)), rng).states
        assert sc.joint_limits_ok(s).all()
        assert not sc.in_collision(s).any()
        assert (np.abs(s[:, [0, 1, 8, 9]]) <= sc.arena_half_size + 1e-12).all()
    np.testing.assert_array_equal(s[:, [2, 7, 10, 15]], yaw_q5)
    assert (sc.kinematic_points(s)[..., 1:, 2] >= MIN_ARM_HEIGHT).all()
    low, high = sc.feature_bounds
    f = sc.features(s)
    assert ((f >= low) & (f <= high)).all()


# ---------------------------------------------------------------------------- collisions
def candle(x, y, yaw):
    return [x, y, yaw, 0.0, 0.0, 0.0, 0.0, 0.0]


def test_bases_that_would_overlap_are_blocked(scenario):
    # facing each other with a 2 cm gap between the chassis fronts, arms straight up
    gap = 0.02
    s = np.array(candle(-0.285 - gap / 2, 0.0, 0.0) + candle(0.285 + gap / 2, 0.0, math.pi))
    assert not scenario.in_collision(s[None])[0]
    for joint in ([BASE_FORWARD, BASE_FORWARD], [BASE_FORWARD, ARM_UP], [ARM_DOWN, BASE_FORWARD]):
        nxt, _, _ = scenario.dynamics(s[None], np.array([joint]))
        np.testing.assert_array_equal(nxt[0, [0, 1, 8, 9]], s[[0, 1, 8, 9]])
    # one robot backs off while the other drives in: the joint outcome is free, both move
    nxt, _, _ = scenario.dynamics(s[None], np.array([[BASE_FORWARD, BASE_BACKWARD]]))
    assert nxt[0, 0] == pytest.approx(s[0] + 0.05) and nxt[0, 8] == pytest.approx(s[8] + 0.05)
    # pybullet agrees that the blocked move would have overlapped
    blocked = s.copy()
    blocked[0] += 0.05
    assert scenario.pybullet_bases_overlap(blocked) and scenario.bases_overlap(blocked[None])[0]


def test_arm_is_blocked_by_the_floor(scenario):
    # arm reaching forward and down towards the floor: repeated arm-down stops above the floor
    s = np.array(candle(-1.5, 0.0, 0.0) + candle(1.5, 0.0, math.pi))
    s[3:8] = [0.0, 1.2, 0.9, 0.9, 0.0]
    for _ in range(60):
        s = scenario.dynamics(s[None], np.array([[ARM_DOWN, ARM_UP]]))[0][0]
    z = scenario.kinematic_points(s[None])[0, 0, :, 2]
    assert z.min() >= MIN_ARM_HEIGHT
    assert scenario.ee_positions(s[None])[0, 0, 2] < 0.1  # it did get low
    again = scenario.dynamics(s[None], np.array([[ARM_DOWN, ARM_UP]]))[0][0]
    np.testing.assert_array_equal(again[:8], s[:8])


def test_base_is_blocked_by_the_other_arm(scenario):
    # robot_0's gripper points horizontally at robot_1's arm column, 12 cm short of touching it
    s = np.array(candle(0.0, 0.0, 0.0) + candle(2.0, 0.0, math.pi))
    s[3:7] = [0.0, 1.2, 0.5, math.pi / 2 - 1.7]
    s[8] = scenario.ee_positions(s[None])[0, 0, 0] + 0.143 + 0.05 + 0.03 + 0.04
    assert not scenario.in_collision(s[None])[0]
    nxt = scenario.dynamics(s[None], np.array([[ARM_DOWN, BASE_FORWARD]]))[0][0]
    assert nxt[8] == s[8]  # robot_1 blocked (it would drive its column into robot_0's gripper)...
    assert nxt[5] != s[5]  # ...while robot_0's own move, free on its own, is executed
    moved = s.copy()
    moved[8] -= 0.05
    assert scenario.in_collision(moved[None])[0]


# ---------------------------------------------------------------------------- reward, success
def test_reward_in_unit_interval_and_one_only_at_the_ideal(scenario):
    rng = np.random.default_rng(6)
    states = random_walk_states(scenario, rng, 64, 30)
    r = scenario.reward(states)
    assert ((r >= 0) & (r < 1)).all()
    ideal = ideal_state()
    np.testing.assert_allclose(scenario.features(ideal[None])[0], [1.0, 0, 0, 0, 0], atol=1e-12)
    assert scenario.reward(ideal[None])[0] == pytest.approx(1.0, abs=1e-12)
    for i in range(16):
        off = ideal.copy()
        off[i] += 0.01
        if i in (7, 15):  # the wrist roll does not move the grasp point
            continue
        assert scenario.reward(off[None])[0] < 1.0 - 1e-6
    # the weights and scales are those documented
    sc = YoubotHandoverScenario(base_weight=0.25, ee_weight=0.75, base_scale=0.2, ee_scale=0.05)
    f = sc.features(states)
    d_base, d_ee = np.hypot(f[:, 0], f[:, 1]), np.linalg.norm(f[:, 2:], axis=1)
    expected = 0.25 / (1 + np.abs(d_base - 1.0) / 0.2) + 0.75 / (1 + d_ee / 0.05)
    np.testing.assert_allclose(sc.reward(states), expected, rtol=1e-12)


def test_success_terminates_the_episode(scenario):
    ideal = ideal_state()
    assert scenario.success(ideal[None])[0] and not scenario.in_collision(ideal[None])[0]
    # one arm step back from the meeting point is not a success; stepping forward again is
    before = scenario.dynamics(ideal[None], np.array([[ARM_BACKWARD, ARM_BACKWARD]]))[0][0]
    assert not scenario.success(before[None])[0]
    rng = np.random.default_rng(7)
    result = scenario.step(before, [ARM_FORWARD, ARM_FORWARD], rng)
    assert result.terminated[0]
    assert result.rewards[0] == pytest.approx(1.0, abs=1e-9)
    half = scenario.step(before, [ARM_FORWARD, BASE_FORWARD], rng)  # ee 3 cm apart: < 5 cm too
    assert half.terminated[0]
    # grasp points together but the bases 1.2 m apart: no hand-over unless the tolerance is off
    far = ideal_state(1.2)
    assert not scenario.success(far[None])[0]
    assert YoubotHandoverScenario(success_base_tolerance=None).success(far[None])[0]
    # the initial distribution never starts in a success
    assert not scenario.success(scenario.sample_initial_states(rng, 500)).any()


def test_initial_states_need_several_steps(scenario):
    rng = np.random.default_rng(8)
    s = scenario.sample_initial_states(rng, 500)
    f = scenario.features(s)
    d_base = np.hypot(f[:, 0], f[:, 1])
    d_ee = np.linalg.norm(f[:, 2:], axis=1)
    assert (d_base >= 1.3 - 1e-9).all() and (d_base <= 1.8 + 0.25).all()
    # a team step changes d_ee by at most 2 * ee_step: needs several steps on average
    assert np.median(d_ee) / (2 * scenario.ee_step) > 5
    assert not scenario.in_collision(s).any() and scenario.joint_limits_ok(s).all()


# ---------------------------------------------------------------------------- batching, determinism
def test_step_batch_equals_single_steps(scenario):
    rng = np.random.default_rng(9)
    states = random_walk_states(scenario, rng, 16, 10)
    for _ in range(5):
        actions = rng.integers(0, 10, size=(states.shape[0], 2))
        before = states.copy()
        batch = scenario.step_batch(states, actions, rng)
        np.testing.assert_array_equal(states, before)  # inputs untouched
        for i in range(states.shape[0]):
            one = scenario.step(states[i], actions[i], rng)
            np.testing.assert_array_equal(one.states[0], batch.states[i])
            assert one.rewards[0] == batch.rewards[i] and one.terminated[0] == batch.terminated[i]
        states = batch.states


def test_determinism_for_a_fixed_seed():
    def rollout(seed):
        sc = YoubotHandoverScenario()
        rng = np.random.default_rng(seed)
        s = sc.sample_initial_states(rng, 32)
        trace = [s]
        for _ in range(40):
            res = sc.step_batch(s, rng.integers(0, 10, size=(32, 2)), rng)
            s = res.states
            trace += [s, res.rewards[:, None], res.slipped]
        return np.concatenate([t.reshape(32, -1).astype(np.float64) for t in trace], axis=1)

    np.testing.assert_array_equal(rollout(11), rollout(11))
    assert not np.array_equal(rollout(11), rollout(12))


def test_state_resolution_separates_one_step(scenario):
    rng = np.random.default_rng(10)
    s = scenario.sample_initial_states(rng, 300)
    s[:, 8] = scenario.arena_half_size  # robot_1 at the border: its base-backward is blocked
    actions = np.stack([rng.integers(0, 10, size=300), np.full(300, BASE_BACKWARD)], axis=1)
    nxt, _, _ = scenario.dynamics(s, actions)
    np.testing.assert_array_equal(nxt[:, 8:], s[:, 8:])
    moved = np.any(nxt != s, axis=1)
    changed = np.any(scenario.state_keys(nxt) != scenario.state_keys(s), axis=1)
    assert moved.mean() > 0.9
    np.testing.assert_array_equal(changed, moved)


# ---------------------------------------------------------------------------- pybullet resources
def test_render_returns_a_picture(scenario):
    rng = np.random.default_rng(12)
    img = scenario.render(scenario.initial_state(rng), width=96, height=64)
    assert img.shape == (64, 96, 3) and img.dtype == np.uint8
    assert img.std() > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 20
    red = (img[..., 0] > 150) & (img[..., 1] < 100) & (img[..., 2] < 100)
    blue = (img[..., 2] > 150) & (img[..., 0] < 100)
    assert red.sum() > 5 and blue.sum() > 5  # both robots are in view


def _connected(ids):
    return sum(p.getConnectionInfo(physicsClientId=i)["isConnected"] for i in ids)


def test_no_pybullet_client_leak():
    rng = np.random.default_rng(13)
    ids = set()
    probe = range(0, 64)
    before = _connected(probe)
    for _ in range(200):
        sc = YoubotHandoverScenario()
        assert sc.bullet_client_id is None  # lazily created
        sc.render(sc.initial_state(rng), width=16, height=16)
        ids.add(sc.bullet_client_id)
        sc.close()
        assert sc.bullet_client_id is None
        sc.close()  # idempotent
    assert _connected(ids) == 0
    assert _connected(probe) == before
    # a scenario dropped without close() is released by its finaliser
    sc = YoubotHandoverScenario()
    sc.render(sc.initial_state(rng), width=8, height=8)
    cid = sc.bullet_client_id
    del sc
    assert p.getConnectionInfo(physicsClientId=cid)["isConnected"] == 0


def test_urdf_is_package_data_with_the_published_dimensions():
    urdf = resources.files("qcp_envs").joinpath("assets", "youbot.urdf")
    assert urdf.is_file()
    root = ET.fromstring(urdf.read_text())
    links = {link.get("name"): link for link in root.iter("link")}
    box = links["base_link"].find("collision/geometry/box").get("size")
    assert [float(v) for v in box.split()] == [0.570, 0.360, 0.100]
    assert float(links["wheel_front_left"].find("visual/geometry/cylinder").get("radius")) == 0.0475
    joints = {j.get("name"): j for j in root.iter("joint")}
    for i in range(5):
        lim = joints[f"arm_joint_{i + 1}"].find("limit")
        assert float(lim.get("lower")) == pytest.approx(JOINT_LOWER[i], abs=1e-6)
        assert float(lim.get("upper")) == pytest.approx(JOINT_UPPER[i], abs=1e-6)
    for side in ("left", "right"):
        lim = joints[f"gripper_finger_joint_{side}"].find("limit")
        assert (float(lim.get("lower")), float(lim.get("upper"))) == (0.0, 0.0115)


# ---------------------------------------------------------------------------- the protocol surface
def test_spaces_and_names(scenario):
    assert scenario.name == "youbot_handover"
    assert scenario.agent_names == ("robot_0", "robot_1")
    assert scenario.action_names == (
        "arm-up", "arm-down", "arm-forward", "arm-backward", "arm-right", "arm-left",
        "base-forward", "base-backward", "base-left", "base-right",
    )
    assert scenario.n_features == 5 and scenario.state_dim == 16
    assert scenario.state_resolution.shape == (5,)
    obs = scenario.observations(scenario.sample_initial_states(np.random.default_rng(0), 3))
    assert obs.shape == (3, 2, 7)


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"base_step": 0}, "base_step"),
        ({"ee_step": -0.01}, "ee_step"),
        ({"base_weight": 1.5}, "base_weight"),
        ({"ee_weight": "heavy"}, "ee_weight"),
        ({"base_weight": 0.3, "ee_weight": 0.3}, "base_weight"),
        ({"desired_base_distance": 0.0}, "desired_base_distance"),
        ({"handover_distance": -0.05}, "handover_distance"),
        ({"success_base_tolerance": 0.0}, "success_base_tolerance"),
        ({"base_scale": float("nan")}, "base_scale"),
        ({"ee_scale": None}, "ee_scale"),
        ({"max_joint_step": 2.0}, "max_joint_step"),
        ({"arena_half_size": 0.5}, "arena_half_size"),
        ({"initial_distance": (0.3, 0.4)}, "initial_distance"),
        ({"initial_distance": 1.5}, "initial_distance"),
        ({"initial_lateral": -1}, "initial_lateral"),
        ({"initial_yaw": 1.0}, "initial_yaw"),
        ({"slip_prob": 1.2}, "slip_prob"),
        ({"max_cycles": 0}, "max_cycles"),
    ],
)
def test_bad_kwargs_raise_value_error_naming_them(kwargs, name):
    with pytest.raises(ValueError, match=name):
        YoubotHandoverScenario(**kwargs)
