"""The rules of CoopNav and DoorPassing as the env cards state them."""

from __future__ import annotations

import numpy as np
import pytest

from qcp_envs.scenarios.coop_nav import CoopNavScenario
from qcp_envs.scenarios.door_passing import DoorPassingScenario

NOOP, UP, DOWN, RIGHT, LEFT = range(5)


def nav_step(game, robots_targets, actions):
    state = np.array(robots_targets, dtype=float).reshape(1, -1)
    nxt, reward, success = game.dynamics(state, np.array([actions]))
    return nxt[0].reshape(-1, 4), float(reward[0]), bool(success[0])


# ---------------------------------------------------------------- CoopNav
def test_coop_nav_moves_and_walls():
    game = CoopNavScenario(n_agents=1, grid_size=4)
    cells, _, _ = nav_step(game, [1, 1, 3, 3], [UP])
    assert list(cells[0, :2]) == [1, 2]
    for action, expected in [(DOWN, [1, 0]), (RIGHT, [2, 1]), (LEFT, [0, 1]), (NOOP, [1, 1])]:
        assert list(nav_step(game, [1, 1, 3, 3], [action])[0][0, :2]) == expected
    assert list(nav_step(game, [0, 0, 3, 3], [LEFT])[0][0, :2]) == [0, 0]  # off the grid: stays
    assert list(nav_step(game, [3, 3, 0, 0], [UP])[0][0, :2]) == [3, 3]


def test_coop_nav_reward_is_inverse_to_summed_manhattan_distance():
    game = CoopNavScenario(n_agents=2, grid_size=4)
    _, r_far, _ = nav_step(game, [0, 0, 3, 3, 3, 0, 0, 3], [NOOP, NOOP])  # D = 6 + 6
    _, r_near, _ = nav_step(game, [2, 3, 3, 3, 0, 2, 0, 3], [NOOP, NOOP])  # D = 1 + 1
    assert r_far == pytest.approx(1 / (1 + 12 / 2)) and r_near == pytest.approx(1 / (1 + 2 / 2))
    _, r_home, success = nav_step(game, [2, 3, 3, 3, 0, 2, 0, 3], [RIGHT, UP])
    assert r_home == 1.0 and success


def test_coop_nav_collisions_block_and_cost():
    game = CoopNavScenario(n_agents=2, grid_size=4, collision_penalty=0.5)
    # both move into cell (1, 0): both stay, both collided
    cells, reward, _ = nav_step(game, [0, 0, 3, 3, 2, 0, 3, 2], [RIGHT, LEFT])
    assert cells[:, :2].tolist() == [[0, 0], [2, 0]]
    d = 6 + 3
    assert reward == pytest.approx(max(0.0, 1 / (1 + d / 2) - 0.5))
    # swapping cells is a collision too
    cells, _, _ = nav_step(game, [0, 0, 3, 3, 1, 0, 3, 2], [RIGHT, LEFT])
    assert cells[:, :2].tolist() == [[0, 0], [1, 0]]
    # following a robot that moves away is fine
    cells, _, _ = nav_step(game, [0, 0, 3, 3, 1, 0, 3, 2], [RIGHT, RIGHT])
    assert cells[:, :2].tolist() == [[1, 0], [2, 0]]
    # a chain: robot 1 is blocked by a wall, so robot 0 moving into it is sent back as well
    game3 = CoopNavScenario(n_agents=3, grid_size=4)
    cells, _, _ = nav_step(game3, [1, 0, 0, 0, 2, 0, 0, 1, 3, 0, 0, 2], [RIGHT, RIGHT, RIGHT])
    assert cells[:, :2].tolist() == [[1, 0], [2, 0], [3, 0]]


def test_coop_nav_initial_states():
    game = CoopNavScenario(n_agents=3, grid_size=4)
    states = game.sample_initial_states(np.random.default_rng(0), 500).reshape(500, 3, 4)
    robots = states[:, :, 0] + 4 * states[:, :, 1]
    targets = states[:, :, 2] + 4 * states[:, :, 3]
    assert all(len(set(r)) == 3 for r in robots) and all(len(set(t)) == 3 for t in targets)
    assert not np.any(np.all(robots == targets, axis=1))


# ---------------------------------------------------------------- DoorPassing
def door_state(r0, t0, r1, t1):
    return np.array([*r0, *t0, *r1, *t1], dtype=float)


def door_step(game, state, actions):
    nxt, reward, success = game.dynamics(state[None], np.array([actions]))
    return nxt[0], float(reward[0]), bool(success[0])


def test_door_wall_blocks_and_door_lets_through():
    game = DoorPassingScenario()
    # robot 0 just left of the wall, low: moving right would hit the wall
    state = door_state((1.25, 0.5), (2.5, 0.5), (2.5, 1.0), (0.5, 0.5))
    nxt, _, _ = door_step(game, state, [RIGHT, NOOP])
    assert nxt[0] == 1.25
    # in front of the door (centre 1.6): moving right passes into the door
    state = door_state((1.25, 1.6), (2.5, 0.5), (2.5, 0.5), (0.5, 0.5))
    nxt, _, _ = door_step(game, state, [RIGHT, NOOP])
    assert nxt[0] == pytest.approx(1.45)
    nxt, _, _ = door_step(game, nxt, [RIGHT, NOOP])
    nxt, _, _ = door_step(game, nxt, [RIGHT, NOOP])
    assert nxt[0] == pytest.approx(1.85)  # through to the other side
    # the room's border blocks
    state = door_state((0.16, 0.16), (2.5, 0.5), (2.5, 1.0), (0.5, 0.5))
    nxt, _, _ = door_step(game, state, [LEFT, NOOP])
    assert nxt[:2].tolist() == [0.16, 0.16]


def test_door_admits_one_robot_at_a_time():
    game = DoorPassingScenario()
    # both robots in the doorway from both sides: they would overlap, so both go back
    state = door_state((1.3, 1.6), (2.5, 0.5), (1.7, 1.6), (0.5, 0.5))
    nxt, _, _ = door_step(game, state, [RIGHT, LEFT])
    assert nxt[0] == 1.3 and nxt[4] == 1.7
    # a robot never moves into one that stands still
    state = door_state((1.2, 1.6), (2.5, 0.5), (1.5, 1.6), (0.5, 0.5))
    nxt, _, _ = door_step(game, state, [RIGHT, NOOP])
    assert nxt[0] == 1.2
    # random walks never let discs overlap each other or the wall
    rng = np.random.default_rng(0)
    states = game.sample_initial_states(rng, 256)
    for _ in range(150):
        states, _, _ = game.dynamics(states, rng.integers(0, 5, (256, 2)))
        s = states.reshape(-1, 2, 4)
        gap = np.linalg.norm(s[:, 0, :2] - s[:, 1, :2], axis=1)
        assert np.all(gap >= 2 * game.robot_radius - 1e-9)
        assert np.all(game._wall_clearance(s[:, :, 0], s[:, :, 1]) >= game.robot_radius - 1e-9)


def test_door_reward_components_and_success():
    game = DoorPassingScenario()
    at_home = door_state((2.5, 0.5), (2.5, 0.5), (0.5, 0.5), (0.5, 0.5))
    _, reward, success = door_step(game, at_home, [NOOP, NOOP])
    assert success and reward == pytest.approx(1.0)  # home, far from the wall and from each other
    far = door_state((0.5, 0.5), (2.5, 0.5), (2.5, 0.5), (0.5, 0.5))
    _, r_far, success = door_step(game, far, [NOOP, NOOP])
    assert not success and r_far < 0.6
    close = door_state((2.5, 0.5), (2.5, 0.5), (2.5, 0.85), (0.5, 0.5))
    close_but_apart = door_state((2.5, 0.5), (2.5, 0.5), (2.5, 1.5), (0.5, 0.5))
    assert door_step(game, close, [NOOP, NOOP])[1] < door_step(game, close_but_apart, [NOOP, NOOP])[1]
    hugging_wall = door_state((1.25, 0.5), (1.25, 0.5), (0.5, 0.5), (0.5, 0.5))
    away_from_wall = door_state((0.9, 0.5), (0.9, 0.5), (0.2, 1.5), (0.2, 1.5))
    assert door_step(game, hugging_wall, [NOOP, NOOP])[1] < 1.0 == pytest.approx(
        door_step(game, away_from_wall, [NOOP, NOOP])[1])


def test_door_greedy_distance_following_deadlocks_at_the_wall():
    """The property the benchmark relies on: following the distance term greedily stalls."""
    game = DoorPassingScenario(slip_prob=0.0)
    states = game.sample_initial_states(np.random.default_rng(3), 64)
    for _ in range(40):
        best = None
        for a0 in range(5):
            for a1 in range(5):
                _, r, _ = game.dynamics(states, np.tile([a0, a1], (len(states), 1)))
                best = r[:, None] if best is None else np.hstack([best, r[:, None]])
        joint = np.argmax(best, axis=1)
        states, _, _ = game.dynamics(states, np.stack([joint // 5, joint % 5], axis=1))
    s = states.reshape(-1, 2, 4)
    crossed = (s[:, 0, 0] > game.width / 2) & (s[:, 1, 0] < game.width / 2)
    assert crossed.mean() < 0.2


def test_door_bad_geometry_is_refused():
    with pytest.raises(ValueError, match="door_width"):
        DoorPassingScenario(door_width=0.2)
    with pytest.raises(ValueError, match="door_center"):
        DoorPassingScenario(door_center=1.9)
    with pytest.raises(ValueError, match="weights"):
        DoorPassingScenario(weights=(0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="step"):
        DoorPassingScenario(step=-1)


@pytest.mark.parametrize("n_agents, grid_size", [(3, 4), (4, 4), (2, 2), (5, 3)])
def test_compiled_coop_nav_step_equals_the_numpy_rules(n_agents, grid_size):
    """The numba kernel behind CoopNavScenario.dynamics is the numpy reference, bit for bit,
    collisions included (thousands of them in these batches)."""
    from qcp_envs.scenarios import coop_nav

    if coop_nav._compiled_step is None:
        pytest.skip("numba is not installed: dynamics is dynamics_numpy")
    game = coop_nav.CoopNavScenario(n_agents=n_agents, grid_size=grid_size)
    rng = np.random.default_rng(n_agents * 10 + grid_size)
    states = game.sample_initial_states(rng, 5000)
    actions = rng.integers(0, 5, (5000, n_agents))
    fast, reference = game.dynamics(states, actions), game.dynamics_numpy(states, actions)
    for a, b in zip(fast, reference):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    next_states = reference[0].reshape(-1, n_agents, 2, 2)  # per robot [[r_x, r_y], [t_x, t_y]]
    unpenalised = 1.0 / (1.0 + np.abs(next_states[:, :, 0] - next_states[:, :, 1]).sum(axis=(1, 2)) / n_agents)
    assert (reference[1] < unpenalised - 1e-12).sum() > 100  # the batch has collisions
