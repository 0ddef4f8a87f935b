"""Exact optimal references (qcp_envs.optimal): value iteration against brute-force expectimax,
the door's optimum crosses where a greedy team deadlocks, and eval's reference rows."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from qcp_envs.optimal import OptimalPolicy, StateSpaceTooLarge, joint_actions, solve
from qcp_envs.scenarios.coop_nav import CoopNavScenario
from qcp_envs.scenarios.door_passing import DoorPassingScenario


def expectimax(game, state, depth, gamma, memo=None):
    """Brute force: max over intended joint actions of the expectation over every agent's slip
    outcome, written out from Scenario.slip's definition (each agent independently keeps its
    action w.p. 1 - p, or draws one uniformly, which may be the same); states are memoised."""
    memo = {} if memo is None else memo
    key = (state.tobytes(), depth)
    if depth == 0 or key in memo:
        return memo.get(key, 0.0)
    n, p = game.n_actions, game.slip_prob
    outcomes = {}
    for executed in itertools.product(range(n), repeat=game.n_agents):
        nxt, r, done = game.dynamics(state[None], np.array([executed]))
        r = float(r[0])
        outcomes[executed] = r / (1 - gamma) if done[0] else r + gamma * expectimax(game, nxt[0], depth - 1, gamma, memo)
    best = -np.inf
    for intended in itertools.product(range(n), repeat=game.n_agents):
        value = sum(np.prod([(1 - p) * (a == e) + p / n for a, e in zip(intended, executed)]) * w
                    for executed, w in outcomes.items())
        best = max(best, value)
    memo[key] = best
    return best


@pytest.mark.parametrize("game, state", [
    (CoopNavScenario(n_agents=2, grid_size=2, slip_prob=0.2), [0, 0, 1, 1, 1, 1, 0, 0]),
    (DoorPassingScenario(side_columns=2, rows=2, slip_prob=0.3), [1, 0, 3, 0, 3, 1, 1, 0]),
])
def test_finite_horizon_value_iteration_equals_brute_force_expectimax(game, state):
    state = np.array(state, dtype=float)
    for depth in (1, 2, 3):
        exact = solve(game, state, gamma=0.8, horizon=depth)
        assert exact.value(state) == pytest.approx(expectimax(game, state, depth, 0.8), abs=1e-10)


def test_converged_values_are_the_bellman_fixed_point():
    game = CoopNavScenario(n_agents=2, grid_size=3)
    start = game.sample_initial_states(np.random.default_rng(0), 1)[0]
    sol = solve(game, start, gamma=0.8, tol=1e-12)
    rng = np.random.default_rng(1)
    for row in rng.choice(len(sol.states), 5, replace=False):
        state = sol.states[row]
        # one backup by brute force with the converged values at the leaves
        n, p = game.n_actions, game.slip_prob
        q = []
        for intended in joint_actions(game):
            value = 0.0
            for executed in joint_actions(game):
                prob = np.prod([(1 - p) * (a == e) + p / n for a, e in zip(intended, executed)])
                nxt, r, done = game.dynamics(state[None], executed[None])
                value += prob * (r[0] / 0.2 if done[0] else r[0] + 0.8 * sol.value(nxt[0]))
            q.append(value)
        assert sol.values[row] == pytest.approx(max(q), abs=1e-9)
        assert sol.q[row] == pytest.approx(q, abs=1e-9)


def rollouts(game, act, starts, seed):
    rng = np.random.default_rng(seed)
    successes, steps = [], []
    for state in starts:
        for t in range(game.max_cycles):
            step = game.step(state, act(state), rng)
            state = step.states[0]
            if step.terminated[0]:
                break
        successes.append(bool(step.terminated[0]))
        steps.append(t + 1)
    return np.array(successes), np.array(steps)


def greedy_team(game):
    """The joint action of highest immediate reward: a team that follows the shaped reward."""
    joints = joint_actions(game)

    def act(state):
        _, reward, _ = game.dynamics(np.repeat(state[None], len(joints), axis=0), joints)
        return joints[int(reward.argmax())]
    return act


def test_the_door_optimum_crosses_where_a_greedy_team_deadlocks():
    """The properties the reworked DoorPassing is built for (docs/envs.md), under the paper's
    gamma = 0.8 and 5% slip: the optimal team crosses in >= 95% of episodes, a one-step greedy
    team stays stuck at the wall in most."""
    game = DoorPassingScenario()
    starts = game.sample_initial_states(np.random.default_rng(0), 40)
    optimal = OptimalPolicy(game, gamma=0.8)
    crossed, steps = rollouts(game, optimal, starts, seed=1)
    assert crossed.mean() >= 0.95
    assert 5 <= np.median(steps) <= 15  # the crossing is a detour of several steps
    stuck, _ = rollouts(game, greedy_team(game), starts, seed=1)
    assert stuck.mean() <= 0.2
    # the deadlock is worth less than the crossing to the exact values
    deadlock = starts[0].copy()
    deadlock[[0, 1, 4, 5]] = [game.wall_column - 1, deadlock[3], game.wall_column + 1, deadlock[7]]
    _, r, _ = game.dynamics(deadlock[None], np.zeros((1, 2), dtype=np.int64))
    assert optimal.value(deadlock) > r[0] / 0.2


def test_optimal_policy_beats_every_other_choice_in_expectation():
    """Acting optimally is at least as good as any fixed joint action followed by the optimum."""
    game = CoopNavScenario()
    start = game.sample_initial_states(np.random.default_rng(3), 1)[0]
    sol = solve(game, start, gamma=0.8)
    row = sol.row(start)
    assert sol.values[row] == pytest.approx(sol.q[row].max())
    assert np.all(sol.q[row] <= sol.values[row] + 1e-12)
    assert sol.action(start).shape == (3,)


def test_too_many_states_is_a_clear_error():
    game = CoopNavScenario(n_agents=3, grid_size=4)
    start = game.sample_initial_states(np.random.default_rng(0), 1)[0]
    with pytest.raises(StateSpaceTooLarge, match="max_states=100"):
        solve(game, start, max_states=100)
    with pytest.raises(ValueError, match="gamma"):
        solve(game, start, gamma=1.0)


@pytest.mark.parametrize("n_agents", [2, 3])
def test_the_states_reachable_are_the_placements_of_the_robots(n_agents):
    """Targets fixed, robots on distinct cells: P(16, N) placements, less the success (not expanded)."""
    import math

    game = CoopNavScenario(n_agents=n_agents, grid_size=4)
    start = game.sample_initial_states(np.random.default_rng(1), 1)[0]
    sol = solve(game, start)
    assert len(sol.values) == math.perm(16, n_agents) - 1
    assert sol.q.shape == (len(sol.values), 5 ** n_agents)


def test_too_many_transitions_is_refused_before_any_big_allocation():
    """Four robots on 5x5 (the scaling's CoopNav-4): 303,599 states x 625 joint actions from a
    start; the bound on (state, joint action) pairs refuses it at once, before the layer's arrays."""
    import tracemalloc

    game = CoopNavScenario(n_agents=4, grid_size=5)
    start = game.sample_initial_states(np.random.default_rng(0), 1)[0]
    tracemalloc.start()
    try:
        with pytest.raises(StateSpaceTooLarge, match="max_transitions=1,000,000"):
            solve(game, start, max_transitions=1_000_000)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 200 * 2**20  # the last layer allowed is a few 100k pairs, not the next one's millions
    with pytest.raises(StateSpaceTooLarge, match="joint actions"):  # 5^8 pairs for a single state: refused first
        solve(CoopNavScenario(n_agents=8, grid_size=7), np.zeros(32), max_transitions=100_000)
    with pytest.raises(StateSpaceTooLarge, match="max_transitions"):
        OptimalPolicy(game, max_transitions=1_000).value(start)
    with pytest.raises(ValueError, match="max_transitions"):
        solve(game, start, max_transitions=0)


def test_reference_rows_are_reproducible_and_cached(tmp_path):
    from eval.configs import load_experiment, run_seeds
    from eval.reference import reference_runs

    config = load_experiment("paper", quick=True)
    first = reference_runs(config, tmp_path, games=["door", "coopnav"], log=lambda *_: None)
    assert set(first["algo"]) == {"optimal"} and len(first) == 2 * len(run_seeds(config))
    assert (first.loc[first["game"] == "door", "plan_success_rate"] == 1.0).all()
    again = reference_runs(config, tmp_path / "other", games=["door", "coopnav"], log=lambda *_: None)
    cols = ["game", "seed", "final_reward", "plan_success_rate", "plan_reward"]
    assert first[cols].equals(again[cols])
    logged = []
    cached = reference_runs(config, tmp_path, games=["door", "coopnav"], log=logged.append)
    assert logged == [] and cached[cols].equals(first[cols])  # read back, not recomputed
