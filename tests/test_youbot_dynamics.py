"""YoubotHandover's compiled ``dynamics`` and ``features`` against the pure-numpy model
(``_dynamics_numpy``, ``solve_arm_step``, ``_features_numpy``: the reference, as first written):
equal to 1e-12 on many varied states for all 100 joint actions, for the default and for
non-default parameters, and the numpy model itself when numba is missing. The numpy model is
checked against pybullet in test_youbot_handover.py."""

from __future__ import annotations

import itertools
import math
import sys

import numpy as np
import pytest

from qcp_envs.scenarios.youbot_handover import JOINT_LOWER, JOINT_UPPER, YoubotHandoverScenario, ee_base

N_ACTIONS = 10
ALL_JOINT_ACTIONS = np.array(list(itertools.product(range(N_ACTIONS), repeat=2)), dtype=np.int64)  # (100, 2)


def random_walk(sc: YoubotHandoverScenario, rng: np.random.Generator, n: int, steps: int, every: int) -> np.ndarray:
    """Every ``every``-th state of ``n`` random walks of ``steps`` steps from the initial distribution."""
    s = sc.sample_initial_states(rng, n)
    out = [s]
    for t in range(1, steps + 1):
        s = sc._dynamics_numpy(s, rng.integers(0, N_ACTIONS, size=(n, 2)))[0]
        if t % every == 0:
            out.append(s)
    return np.concatenate(out)


def varied_states(sc: YoubotHandoverScenario, seed: int, n: int) -> np.ndarray:
    """About ``5 n`` states that exercise every rule of the model: walks from the initial
    distribution; bases close together with arbitrary headings (chassis and arm contacts, the
    resolution of simultaneous moves); arm joints anywhere in their limits (infeasible steps,
    states already in collision, targets behind the joint-1 axis); bases at the arena border;
    states around the hand-over (successes)."""
    rng = np.random.default_rng(seed)
    walks = random_walk(sc, rng, n // 4, 40, 10)[:n]
    close_sc = YoubotHandoverScenario(
        base_step=sc.base_step, ee_step=sc.ee_step, max_joint_step=sc.max_joint_step,
        arena_half_size=sc.arena_half_size, initial_distance=(0.58, 0.8), initial_lateral=0.5,
        initial_yaw=math.radians(30.0), slip_prob=0.0,
    )
    close = random_walk(close_sc, rng, n // 4, 40, 10)[:n]
    close = close.reshape(-1, 2, 8)
    close[:, :, 2] = rng.uniform(-math.pi, math.pi, size=close.shape[:2])  # any heading
    close = close.reshape(-1, 16)
    wild = sc.sample_initial_states(rng, n).reshape(n, 2, 8)
    wild[:, :, 3:] = rng.uniform(JOINT_LOWER, JOINT_UPPER, size=(n, 2, 5))
    wild[: n // 2, :, 2] = rng.uniform(-math.pi, math.pi, size=(n // 2, 2))
    wild = wild.reshape(n, 16)
    border = random_walk(sc, rng, n // 4, 40, 10)[:n].reshape(-1, 2, 8)
    side = rng.integers(0, 2, size=border.shape[:2])
    border[:, :, 0] = np.where(side, 1.0, -1.0) * sc.arena_half_size * rng.uniform(0.97, 1.0, size=side.shape)
    border = border.reshape(-1, 16)
    # around the hand-over: bases about desired_base_distance apart, straight arms leaning towards
    # each other so that the grasp points (nearly) meet, joints perturbed
    near = np.zeros((n, 2, 8))
    bx = sc.desired_base_distance / 2 + rng.uniform(-0.06, 0.06, size=n)
    q2 = np.arcsin(np.clip((bx - 0.143 - 0.033) / (0.155 + 0.135 + 0.218), -1, 1))
    near[:, 0, 0], near[:, 1, 0], near[:, 1, 2] = -bx, bx, math.pi
    near[:, :, 4] = q2[:, None]
    near[:, :, 3:7] += rng.normal(0.0, 0.04, size=(n, 2, 4))
    return np.concatenate([walks, close, wild, border, near.reshape(n, 16)])


def every_joint_action(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each state repeated with each of the 100 joint actions."""
    return np.repeat(states, len(ALL_JOINT_ACTIONS), axis=0), np.tile(ALL_JOINT_ACTIONS, (len(states), 1))


def numpy_model(sc: YoubotHandoverScenario, states: np.ndarray, actions: np.ndarray, chunk: int = 8192):
    """``sc._dynamics_numpy`` in chunks (its temporaries grow with the batch)."""
    parts = [sc._dynamics_numpy(states[i:i + chunk], actions[i:i + chunk]) for i in range(0, len(states), chunk)]
    return tuple(np.concatenate(p) for p in zip(*parts))


def assert_same_outcome(got, expected) -> None:
    (s1, r1, t1), (s0, r0, t0) = got, expected
    assert s1.shape == s0.shape and s1.dtype == np.float64
    np.testing.assert_allclose(s1, s0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(r1, r0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(t1, t0)


SCENARIOS = {
    "default": {},
    "non-default": dict(base_step=0.11, ee_step=0.06, max_joint_step=0.3, arena_half_size=1.2,
                        initial_distance=(0.9, 1.2), desired_base_distance=0.8, base_weight=0.3, ee_weight=0.7,
                        base_scale=0.2, ee_scale=0.05, handover_distance=0.08, success_base_tolerance=None),
}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_dynamics_equals_the_numpy_model_for_every_joint_action(name):
    sc = YoubotHandoverScenario(slip_prob=0.0, **SCENARIOS[name])
    states, actions = every_joint_action(varied_states(sc, seed=20 + len(name), n=200))
    expected = numpy_model(sc, states, actions)
    assert_same_outcome(sc.dynamics(states, actions), expected)
    # the states do exercise the rules: arm steps that succeed and that are infeasible, base moves
    # that are blocked and that are not, successes
    nxt = expected[0].reshape(-1, 2, 8)
    cur = states.reshape(-1, 2, 8)
    arm, moved_arm = actions < 6, np.any(nxt[..., 3:] != cur[..., 3:], axis=-1)
    moved_base = np.any(nxt[..., :2] != cur[..., :2], axis=-1)
    assert 0.3 < moved_arm[arm].mean() < 0.95
    assert 0.3 < moved_base[~arm].mean() < 0.99
    assert expected[2].any()


def test_dynamics_equals_the_numpy_model_on_any_batch_shape_and_layout():
    sc = YoubotHandoverScenario(slip_prob=0.0)
    states = varied_states(sc, seed=3, n=40)
    rng = np.random.default_rng(4)
    actions = rng.integers(0, N_ACTIONS, size=(len(states), 2))
    for rows in (slice(0, 0), slice(0, 1), slice(1, 2), slice(None, None, 3)):  # empty, one, strided
        assert_same_outcome(sc.dynamics(states[rows], actions[rows]), sc._dynamics_numpy(states[rows], actions[rows]))
    fortran = np.asfortranarray(states)
    assert_same_outcome(sc.dynamics(fortran, actions.tolist()), sc._dynamics_numpy(states, actions))
    before = states.copy()
    sc.dynamics(states, actions)
    np.testing.assert_array_equal(states, before)  # inputs untouched


def test_features_reward_and_success_equal_the_numpy_model():
    sc = YoubotHandoverScenario(slip_prob=0.0)
    states = varied_states(sc, seed=5, n=200)
    np.testing.assert_allclose(sc.features(states), sc._features_numpy(states), rtol=0, atol=1e-12)
    np.testing.assert_allclose(sc.features(states[0]), sc._features_numpy(states[:1]), rtol=0, atol=1e-12)
    assert sc.features(states[:0]).shape == (0, 5)
    f = sc._features_numpy(states)
    d_base, d_ee = np.hypot(f[:, 0], f[:, 1]), np.sqrt(f[:, 2] ** 2 + f[:, 3] ** 2 + f[:, 4] ** 2)
    np.testing.assert_allclose(sc.reward(states), sc._reward(d_base, d_ee), rtol=0, atol=1e-12)


@pytest.mark.parametrize("max_joint_step", [0.5, 0.15, 1.5])
def test_compiled_ik_equals_solve_arm_step(max_joint_step):
    """The compiled IK prunes candidates by lower bounds on their cost: it must still find the
    numpy model's solution (or infeasibility) for any joints (even outside their limits) and any
    target, near or far."""
    from qcp_envs.scenarios import _youbot_kernel as kernel

    sc = YoubotHandoverScenario(max_joint_step=max_joint_step)
    rng = np.random.default_rng(6)
    n = 6000
    q = rng.uniform(JOINT_LOWER, JOINT_UPPER, size=(n, 5))
    q[: n // 2, :4] = rng.uniform([-1, -0.4, 0.0, -0.2], [1, 0.9, 1.9, 1.6], size=(n // 2, 4))  # ready box
    q[-n // 10:] = rng.uniform(JOINT_LOWER - 1.5, JOINT_UPPER + 1.5, size=(n // 10, 5))  # beyond the limits
    ee = ee_base(q)
    step = rng.normal(size=(n, 3))
    step *= rng.choice([0.01, 0.03, 0.06, 0.15], size=(n, 1)) / np.linalg.norm(step, axis=1, keepdims=True)
    target = ee + step
    feasible, q_new = sc.solve_arm_step(q, target)
    assert 0.1 < feasible.mean() < 0.95
    for i in range(n):
        q1, q2, q3, q4 = q[i, :4]
        t3, t4 = q2 + q3, q2 + q3 + q4
        ok, *solution = kernel.solve_arm_step(q1, q2, q3, q4, math.sin(q2), math.cos(q2), math.sin(t3),
                                              math.cos(t3), math.sin(t4), math.cos(t4), math.cos(q1), math.sin(q1),
                                              *target[i], max_joint_step)
        assert ok == feasible[i], i
        if ok:
            np.testing.assert_allclose(solution[:4], q_new[i, :4], rtol=0, atol=1e-12, err_msg=str(i))
            np.testing.assert_allclose(solution[4:], [math.cos(solution[0]), math.sin(solution[0]),
                                                      math.sin(solution[1]), math.cos(solution[1])], rtol=0, atol=0)


def test_actions_out_of_range_raise():
    sc = YoubotHandoverScenario()
    state = sc.sample_initial_states(np.random.default_rng(0), 1)
    for bad in ([[0, 10]], [[-1, 0]]):
        with pytest.raises(ValueError, match=r"\[0, 10\)"):
            sc.dynamics(state, np.array(bad))
    with pytest.raises(ValueError):
        sc.dynamics(state, np.array([[0, 1, 2]]))  # not one action per robot


def test_without_numba_the_numpy_model_runs(monkeypatch):
    import qcp_envs.scenarios
    import qcp_envs.scenarios.youbot_handover as yh

    sc = YoubotHandoverScenario(slip_prob=0.0)
    states = varied_states(sc, seed=7, n=20)
    actions = np.random.default_rng(8).integers(0, N_ACTIONS, size=(len(states), 2))
    import qcp_envs.kernels

    monkeypatch.setattr(qcp_envs.kernels, "numba", None)  # what `import numba` failing leaves
    monkeypatch.delitem(sys.modules, "qcp_envs.scenarios._youbot_kernel", raising=False)
    monkeypatch.delattr(qcp_envs.scenarios, "_youbot_kernel", raising=False)
    yh._compiled.cache_clear()
    try:
        with pytest.warns(RuntimeWarning, match="pip install numba"):
            got = sc.dynamics(states, actions)
        expected = sc._dynamics_numpy(states, actions)
        for a, b in zip(got, expected):
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(sc.features(states), sc._features_numpy(states))
    finally:
        yh._compiled.cache_clear()
