"""Exact optimal references: value iteration on a game's pure model, slip included.

A game whose states reachable from a start are finite (CoopNav, DoorPassing: robots on cells,
targets fixed for the episode) is solved exactly. :func:`solve` enumerates the reachable states
by breadth-first search over every *executed* joint action through :meth:`Scenario.dynamics`
(one batched call per layer), then iterates the Bellman optimality operator of the game as the
planners value it:

    Q(s, a) = sum_e P(e | a) W(s, e),   W(s, e) = r(s, e) + gamma V(s')   (s' not a success)
                                        W(s, e) = r(s, e) / (1 - gamma)    (success is absorbing)

where ``P(e | a)`` is the slip model of :meth:`Scenario.slip`: each agent's action is replaced
with probability ``slip_prob`` by a uniformly drawn one, independently, so ``P`` factorises over
agents and is applied axis by axis. :class:`OptimalPolicy` solves lazily, per start, whatever
states it is asked about, and acts greedily on the exact Q: the "optimal" row of eval's tables.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from qcp_envs.core import Scenario
from qcp_envs.checks import check_positive_int, check_probability


class StateSpaceTooLarge(RuntimeError):
    """More states (or state, joint action pairs) are reachable than the solver was allowed to enumerate."""


#: :func:`solve`'s default bound on the (state, executed joint action) pairs it enumerates: about
#: 2.5 GB of tables and temporaries (CoopNav-3 on 4x4 needs 3,359 x 125 = 420k; CoopNav-4 on 5x5
#: would need 303,599 x 625 = 190M, about 9 GiB)
MAX_TRANSITIONS = 50_000_000


def joint_actions(game: Scenario) -> np.ndarray:
    """Every joint action ``(n_actions ** n_agents, n_agents)``, agent 0's action most significant."""
    return np.array(list(itertools.product(range(game.n_actions), repeat=game.n_agents)), dtype=np.int64)


def slip_matrix(game: Scenario) -> np.ndarray:
    """``P[a, e]``: probability that one agent intending ``a`` executes ``e``."""
    n, p = game.n_actions, game.slip_prob
    return (1.0 - p) * np.eye(n) + p / n


def _key_view(game: Scenario, states: np.ndarray) -> np.ndarray:
    """Each state's key row as one opaque scalar (``(B,)``, void dtype), so that ``np.unique``
    compares whole rows; ``.tobytes()`` of one equals the row's bytes."""
    keys = np.ascontiguousarray(game.state_keys(states))
    return keys.view(np.dtype((np.void, keys.dtype.itemsize * keys.shape[1]))).reshape(-1)


def _row_keys(game: Scenario, states: np.ndarray) -> list[bytes]:
    return [key.tobytes() for key in _key_view(game, states)]


@dataclass
class TabularSolution:
    """The exact values of every state reachable from one start.

    ``states[i]`` has value ``values[i]``, exact action values ``q[i]`` (over joint actions, in
    the order of :func:`joint_actions`) and optimal joint action ``policy[i]``."""

    game: Scenario
    gamma: float
    states: np.ndarray  # (S, state_dim)
    index: dict  # state key bytes -> row
    values: np.ndarray  # (S,)
    q: np.ndarray  # (S, n_actions ** n_agents)
    sweeps: int
    joints: np.ndarray  # (n_actions ** n_agents, n_agents): the joint action of each column of q

    @property
    def policy(self) -> np.ndarray:
        return self.joints[self.q.argmax(axis=1)]

    def row(self, state: np.ndarray) -> int:
        key = _row_keys(self.game, np.asarray(state, dtype=np.float64)[None])[0]
        try:
            return self.index[key]
        except KeyError:
            raise KeyError("state is not reachable from this solution's start") from None

    def value(self, state: np.ndarray) -> float:
        return float(self.values[self.row(state)])

    def action(self, state: np.ndarray) -> np.ndarray:
        """The optimal joint action (ties: the lowest joint index, i.e. noop first)."""
        return self.joints[int(self.q[self.row(state)].argmax())]


def solve(game: Scenario, start: np.ndarray, *, gamma: float = 0.8, tol: float = 1e-9,
          max_states: int = 200_000, max_transitions: int = MAX_TRANSITIONS,
          horizon: int | None = None) -> TabularSolution:
    """Value iteration over the states reachable from ``start``.

    :param gamma: discount (the planners' default, the paper's 0.8).
    :param tol: stop when successive values differ by less than this (sup norm).
    :param max_states: refuse (:class:`StateSpaceTooLarge`) beyond this many reachable states.
    :param max_transitions: refuse (:class:`StateSpaceTooLarge`) before expanding a layer that
        would bring the (state, executed joint action) pairs enumerated beyond this many: the
        tables hold one row of ``n_actions ** n_agents`` transitions per state, so at four robots
        on 5x5 (303,599 states x 625) the memory runs out long before ``max_states`` is reached;
        the check comes before the layer's arrays are made, so the refusal costs nothing.
    :param horizon: if given, exactly ``horizon`` Bellman backups from ``V = 0`` (the
        finite-horizon optimum, what an expectimax of that depth computes) instead of convergence.
    """
    gamma = check_probability("gamma", gamma)
    if gamma >= 1.0:
        raise ValueError(f"gamma must be < 1 (success is valued r / (1 - gamma)), got {gamma}")
    check_positive_int("max_states", max_states)
    check_positive_int("max_transitions", max_transitions)
    start = np.asarray(start, dtype=np.float64).reshape(1, game.state_dim)
    n_joint = int(game.n_actions) ** int(game.n_agents)
    expanded = 0

    def refuse(more: int) -> None:
        if expanded + more > max_transitions:
            raise StateSpaceTooLarge(
                f"value iteration on {type(game).__name__} ({game.n_agents} agents, {n_joint:,} joint actions) "
                f"would enumerate more than max_transitions={max_transitions:,} (state, joint action) pairs "
                f"from this start ({expanded:,} so far, {more:,} in the next layer); raise max_transitions "
                "(memory: about 50 bytes a pair) or use a stated reference (a large search) instead")

    refuse(n_joint)
    executed = joint_actions(game)

    # breadth-first enumeration: rows of `next_row` point at states (-1: a success, not expanded)
    states = [start]
    index = {_row_keys(game, start)[0]: 0}
    next_rows, rewards, successes = [], [], []
    frontier, count = start, 1
    while len(frontier):
        refuse(len(frontier) * n_joint)  # before the layer's arrays: len(frontier) * n_joint rows of them
        expanded += len(frontier) * n_joint
        batch = np.repeat(frontier, n_joint, axis=0)
        nxt, reward, success = game.dynamics(batch, np.tile(executed, (len(frontier), 1)))
        rows = np.full(len(batch), -1, dtype=np.int64)
        live = np.flatnonzero(~success)
        # one dict lookup per distinct successor, not per transition; new states get rows in
        # the order of their first transition, as a loop over the transitions would number them
        keys = _key_view(game, nxt[live])
        distinct, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
        distinct_rows = np.empty(len(distinct), dtype=np.int64)
        fresh = []
        for u in np.argsort(first, kind="stable"):
            key = distinct[u].tobytes()
            row = index.get(key)
            if row is None:
                row = index[key] = count
                count += 1
                fresh.append(live[first[u]])
                if count > max_states:
                    raise StateSpaceTooLarge(f"more than max_states={max_states} states are reachable from this "
                                             f"start of {type(game).__name__}; raise max_states or use a stated "
                                             "reference (a large search) instead")
            distinct_rows[u] = row
        rows[live] = distinct_rows[inverse.reshape(-1)]
        next_rows.append(rows.reshape(-1, n_joint))
        rewards.append(reward.reshape(-1, n_joint))
        successes.append(success.reshape(-1, n_joint))
        frontier = nxt[np.asarray(fresh, dtype=np.int64)]
        states.append(frontier)
    next_row = np.concatenate(next_rows)
    reward = np.concatenate(rewards)
    success = np.concatenate(successes)
    terminal_value = np.where(success, reward / (1.0 - gamma), 0.0)
    alive = ~success
    safe_next = np.where(alive, next_row, 0)

    slip = slip_matrix(game)
    slip_t = np.ascontiguousarray(slip.T)
    n_states, n_actions = len(next_row), game.n_actions
    values = np.zeros(n_states)
    sweeps = 0
    while True:
        w = np.where(alive, reward + gamma * values[safe_next], terminal_value).reshape(n_states, n_actions, -1)
        # the intended action of each agent mixes its executed one: contract the leading agent
        # axis and append the result as the last, so after n_agents turns the order is back
        # (a strided matmul, no copies: 3-8x numpy.tensordot with moveaxis, same sums)
        for _ in range(game.n_agents):
            w = np.matmul(w.transpose(0, 2, 1), slip_t).reshape(n_states, n_actions, -1)
        q = w.reshape(n_states, n_joint)
        new_values = q.max(axis=1)
        sweeps += 1
        delta = float(np.abs(new_values - values).max())
        values = new_values
        if (horizon is not None and sweeps >= horizon) or (horizon is None and delta < tol):
            break
    return TabularSolution(game, gamma, np.concatenate(states), index, values, q, sweeps, executed)


class OptimalPolicy:
    """The exact optimal team policy of a game: ``policy(state)`` or ``policy.plan(state)`` gives
    the joint action that maximises the exact Q (solved on first need for each start's reachable
    states and kept; a state of a solved start's component is answered at once).

    It has a planner's ``plan`` so that eval scores it over the same episodes as every algorithm.
    """

    def __init__(self, game: Scenario, *, gamma: float = 0.8, max_states: int = 200_000,
                 max_transitions: int = MAX_TRANSITIONS) -> None:
        self.game = game
        self.gamma = gamma
        self.max_states = max_states
        self.max_transitions = max_transitions
        self.solutions: list[TabularSolution] = []

    def locate(self, state: np.ndarray) -> tuple[TabularSolution, int]:
        """The solution whose reachable states hold ``state`` (solved now if none does) and the
        state's row in it."""
        key = _row_keys(self.game, np.asarray(state, dtype=np.float64)[None])[0]
        for sol in self.solutions:
            row = sol.index.get(key)
            if row is not None:
                return sol, row
        sol = solve(self.game, state, gamma=self.gamma, max_states=self.max_states,
                    max_transitions=self.max_transitions)
        self.solutions.append(sol)
        return sol, sol.index[key]

    def solution(self, state: np.ndarray) -> TabularSolution:
        return self.locate(state)[0]

    def value(self, state: np.ndarray) -> float:
        sol, row = self.locate(state)
        return float(sol.values[row])

    def __call__(self, state: np.ndarray) -> np.ndarray:
        sol, row = self.locate(state)
        return sol.joints[int(sol.q[row].argmax())]

    def plan(self, state: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        return self(state)


__all__ = ["solve", "OptimalPolicy", "TabularSolution", "StateSpaceTooLarge", "MAX_TRANSITIONS", "joint_actions", "slip_matrix"]
