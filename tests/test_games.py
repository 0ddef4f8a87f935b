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
    game = DoorPassingScenario(side_columns=2, rows=3)  # 5 x 3 cells: the wall is column 2, the door (2, 2)
    assert game.columns == 5 and game.wall_column == 2 and game.door_row == 2
    state = door_state((1, 0), (3, 0), (4, 1), (0, 0))
    nxt, _, _ = door_step(game, state, [RIGHT, NOOP])
    assert nxt[:2].tolist() == [1, 0]  # into the wall: stays
    state = door_state((1, 2), (3, 0), (4, 0), (0, 0))
    for expected in ([2, 2], [3, 2]):  # in front of the door: right passes through it
        state, _, _ = door_step(game, state, [RIGHT, NOOP])
        assert state[:2].tolist() == expected
    state = door_state((0, 0), (3, 0), (4, 2), (0, 0))
    assert door_step(game, state, [LEFT, NOOP])[0][:2].tolist() == [0, 0]  # the room's border
    assert door_step(game, state, [DOWN, UP])[0][[0, 1, 4, 5]].tolist() == [0, 0, 4, 2]


def test_door_admits_one_robot_at_a_time():
    game = DoorPassingScenario(side_columns=2, rows=3)
    # both robots step into the door from both sides: both stay
    nxt, _, _ = door_step(game, door_state((1, 2), (3, 0), (3, 2), (0, 0)), [RIGHT, LEFT])
    assert nxt[[0, 4]].tolist() == [1, 3]
    # a robot in the door and one in front of it cannot swap
    nxt, _, _ = door_step(game, door_state((2, 2), (3, 0), (3, 2), (0, 0)), [RIGHT, LEFT])
    assert nxt[[0, 4]].tolist() == [2, 3]
    # a robot never moves into one that stands still, but may follow one that moves on
    assert door_step(game, door_state((1, 2), (3, 0), (2, 2), (0, 0)), [RIGHT, NOOP])[0][0] == 1
    assert door_step(game, door_state((1, 2), (3, 0), (2, 2), (0, 0)), [RIGHT, LEFT])[0][[0, 4]].tolist() == [1, 2]
    nxt = door_step(game, door_state((1, 2), (3, 0), (2, 2), (0, 0)), [RIGHT, RIGHT])[0]
    assert nxt[[0, 4]].tolist() == [2, 3]
    # random walks never put two robots in one cell or a robot in the wall
    rng = np.random.default_rng(0)
    states = game.sample_initial_states(rng, 256)
    for _ in range(150):
        states, _, _ = game.dynamics(states, rng.integers(0, 5, (256, 2)))
        s = states.reshape(-1, 2, 4).astype(int)
        assert np.all(np.any(s[:, 0, :2] != s[:, 1, :2], axis=1))
        assert game.free[s[:, :, 0], s[:, :, 1]].all()


def test_door_reward_components_and_success():
    game = DoorPassingScenario(side_columns=2, rows=3)
    _, reward, success = door_step(game, door_state((3, 0), (3, 0), (1, 0), (1, 0)), [NOOP, NOOP])
    assert success and reward == 1.0  # both home: the success bonus
    _, r_far, success = door_step(game, door_state((0, 0), (4, 0), (4, 0), (0, 0)), [NOOP, NOOP])
    assert not success and 0 < r_far < game.shaping
    # nearer the targets pays more; the wall and a close teammate cost
    near = door_step(game, door_state((0, 0), (3, 0), (4, 1), (0, 1)), [NOOP, NOOP])[1]
    far = door_step(game, door_state((0, 2), (3, 0), (4, 1), (0, 1)), [NOOP, NOOP])[1]
    assert near > far
    beside_wall = door_step(game, door_state((3, 1), (4, 1), (0, 0), (1, 1)), [NOOP, NOOP])[1]
    off_wall = door_step(game, door_state((4, 1), (4, 1), (0, 0), (1, 1)), [NOOP, NOOP])[1]
    assert off_wall > beside_wall
    close = door_step(game, door_state((3, 0), (3, 0), (3, 1), (0, 0)), [NOOP, NOOP])[1]
    apart = door_step(game, door_state((3, 0), (3, 0), (4, 2), (0, 0)), [NOOP, NOOP])[1]
    assert apart > close
    assert game.dynamics(game.sample_initial_states(np.random.default_rng(1), 500),
                         np.random.default_rng(2).integers(0, 5, (500, 2)))[1].max() <= 1.0


def test_door_starts_and_targets_lie_below_the_door_on_opposite_sides():
    game = DoorPassingScenario()
    s = game.sample_initial_states(np.random.default_rng(0), 400).reshape(-1, 2, 4)
    assert np.all(s[:, :, [1, 3]] < game.door_row)
    left, right = s[..., [0, 2]] < game.wall_column, s[..., [0, 2]] > game.wall_column
    assert left[:, 0, 0].all() and right[:, 0, 1].all() and right[:, 1, 0].all() and left[:, 1, 1].all()
    assert len({tuple(row) for row in s.reshape(-1, 8)}) > 50


def test_door_bad_layout_is_refused():
    with pytest.raises(ValueError, match="side_columns"):
        DoorPassingScenario(side_columns=1)
    with pytest.raises(ValueError, match="start_rows"):
        DoorPassingScenario(rows=3, start_rows=3)
    with pytest.raises(ValueError, match="weights"):
        DoorPassingScenario(weights=(0.5, 0.5, 0.5))
    with pytest.raises(ValueError, match="shaping"):
        DoorPassingScenario(shaping=1.0)


def test_compiled_door_step_equals_the_numpy_rules():
    """The numba kernel behind DoorPassingScenario.dynamics is the numpy reference, bit for bit,
    on random walks of several layouts (blocked moves, collisions in the door, success)."""
    from qcp_envs.scenarios import door_passing

    if door_passing._compiled_step is None:
        pytest.skip("numba is not installed: dynamics is the numpy reference itself")
    rng = np.random.default_rng(0)
    for kwargs in ({}, {"side_columns": 3, "rows": 4}, {"rows": 2}):
        game = DoorPassingScenario(**kwargs)
        states = game.sample_initial_states(rng, 512)
        for _ in range(60):
            actions = rng.integers(0, 5, (512, 2))
            fast, numpy_rules = game.dynamics(states, actions), game.dynamics_numpy(states, actions)
            for a, b in zip(fast, numpy_rules):
                np.testing.assert_array_equal(a, b)
            states = fast[0]


@pytest.mark.parametrize("n_agents, grid_size", [(3, 4), (4, 4), (2, 2), (5, 3), (6, 6), (8, 7)])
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
