"""Measure a DoorPassing layout: the exact optimum under gamma = 0.8 and 5 % slip, against the
deadlock and a one-step greedy team (docs/envs.md, "DoorPassing: the design").

    python scripts/door_design.py                      # the defaults
    python scripts/door_design.py rows=4 shaping=0.3   # any DoorPassingScenario keyword
"""
from __future__ import annotations

import ast
import sys

import numpy as np

from qcp_envs.optimal import OptimalPolicy, joint_actions
from qcp_envs.scenarios.door_passing import DoorPassingScenario


def greedy_team(game, state):
    """The joint action of highest immediate reward (no slip), ties to the lowest index."""
    joints = joint_actions(game)
    _, reward, _ = game.dynamics(np.repeat(state[None], len(joints), axis=0), joints)
    return joints[int(reward.argmax())]


def episodes(game, act, starts, seed):
    rng = np.random.default_rng(seed)
    out = []
    for s in starts:
        state, total, n, success = s.copy(), 0.0, 0, False
        for _ in range(game.max_cycles):
            step = game.step(state, act(state), rng)
            state, n = step.states[0], n + 1
            total += float(step.rewards[0])
            if step.terminated[0]:
                success = True
                break
        out.append((success, total / n, n))
    return np.array(out)


def main(argv):
    kwargs = {k: ast.literal_eval(v) for k, v in (a.split("=", 1) for a in argv)}
    game = DoorPassingScenario(**kwargs)
    starts = game.sample_initial_states(np.random.default_rng(0), 100)
    optimal = OptimalPolicy(game, gamma=0.8)
    opt = episodes(game, optimal, starts, 1)
    greedy = episodes(game, lambda s: greedy_team(game, s), starts, 1)
    values = np.array([optimal.value(s) for s in starts])
    # the deadlock's value: the greedy team's fixed point, held forever
    stay = []
    for s in starts:
        state = s.copy()
        for _ in range(20):
            state = game.dynamics(state[None], greedy_team(game, state)[None])[0][0]
        _, r, _ = game.dynamics(state[None], np.zeros((1, 2), dtype=np.int64))
        stay.append(r[0] / 0.2)
    n_states = [len(sol.values) for sol in optimal.solutions]
    print(f"{kwargs or 'defaults'}: {len(optimal.solutions)} layouts, {np.mean(n_states):.0f} states each")
    print(f"  optimal: success {opt[:, 0].mean():.2f}, steps {opt[opt[:, 0] == 1, 2].mean():.1f}, "
          f"reward {opt[:, 1].mean():.3f}, V(start) {values.mean():.3f}")
    print(f"  greedy : success {greedy[:, 0].mean():.2f}, reward {greedy[:, 1].mean():.3f}; "
          f"deadlock held forever V = {np.mean(stay):.3f}")


if __name__ == "__main__":
    main(sys.argv[1:])
