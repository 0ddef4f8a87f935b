"""The hand-over's compiled search taken apart: each piece of a roll-out step timed on its own.

    python -m benchmarks.search_pieces [--reps N]

After the ``search_against`` hand-over setting (vanilla-UCT, 5 iterations, 32 simulations), times
in isolated jitted loops over the same 240 states (random walks of 8 team steps from 30 initial
states) and batches of 15 (a roll-out batch: leaves x 3 roll-outs): the step (slips, the game
kernel's dynamics through :func:`qcp_envs.kernels.kernel_step`, features), the kernel step alone,
the features alone, the visited-set insert and Q-hat with empty caches (every state and row a
miss, as in the hand-over's roll-outs). Prints microseconds of process CPU a state, the median of
5 repetitions (docs/performance.md, "The hand-over's search taken apart").
"""

from __future__ import annotations

import argparse
import json
import time

import gymnasium as gym
import numpy as np


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reps", type=int, default=40)
    args = parser.parse_args(argv)
    import numba

    import qcp_agents.compiled_search as cs
    from baselines import make_agent
    from benchmarks.search_bench import time_ours

    agent = make_agent("vanilla-uct", gym.make("qcp/YoubotHandover-v0"), seed=0, policy_steps=5, n_simulations=32,
                       learning={"refit": "iteration", "samples": "tree"})
    agent.learn(25)
    search, policy, game_model = agent._search, agent.policy, agent.game
    initial = game_model.sample_initial_states(np.random.default_rng(1), 30)
    time_ours(search, policy, initial[:2], agent.iteration + 1)  # loads the compiled search, fills its caches
    search._policy_kernel(policy)
    q, cache, game = search._q_ref, search._cache_ref, search._game  # by reference, as the search takes them
    rng = np.random.default_rng(2)
    walk, s = [], np.ascontiguousarray(initial, dtype=np.float64)
    for _ in range(8):
        s = game_model.dynamics(s, rng.integers(0, game_model.n_actions, (len(s), game_model.n_agents)))[0]
        walk.append(s)
    states = np.ascontiguousarray(np.concatenate(walk))
    joint = np.ascontiguousarray(np.random.default_rng(3).integers(0, game_model.n_actions,
                                                                   (len(states), game_model.n_agents)))
    feats = np.ascontiguousarray(game_model.features(states), dtype=np.float64)
    B = 15

    @numba.njit
    def t_step(game, rng, S, J, B, reps):
        n = 0
        for _ in range(reps):
            for lo in range(0, S.shape[0] - B + 1, B):
                cs._step(game, rng, S[lo:lo + B], J[lo:lo + B].copy())
                n += B
        return n

    @numba.njit
    def t_kernel_step(params, S, J, B, reps):
        n = 0
        out, reward, success = np.empty((B, S.shape[1])), np.empty(B), np.empty(B, dtype=np.bool_)
        for _ in range(reps):
            for lo in range(0, S.shape[0] - B + 1, B):
                cs.kernel_step(params, S[lo:lo + B], J[lo:lo + B], out, reward, success)
                n += B
        return n

    @numba.njit
    def t_features(params, S, B, reps):
        n = 0
        for _ in range(reps):
            for lo in range(0, S.shape[0] - B + 1, B):
                cs.kernel_features(params, S[lo:lo + B])
                n += B
        return n

    @numba.njit
    def t_visit(visited, resolution, F, B, reps):
        n = 0
        owners = np.zeros(B, dtype=np.int64)
        chunks = [cs._feature_keys(resolution, F[lo:lo + B], B) for lo in range(0, F.shape[0] - B + 1, B)]
        for _ in range(reps):
            visited.count[0] = 0
            visited.index[:] = -1
            for keys in chunks:
                cs._visit(visited, owners, keys, B)
                n += B
        return n

    @numba.njit
    def t_q(game, q, cache, F, B, reps):
        n = 0
        slots = np.empty(F.shape[0], dtype=np.int64)
        keys = cs._feature_keys(game.resolution, F, F.shape[0])
        for _ in range(reps):
            cache.used[:] = False
            cache.count[0] = 0
            cache.row_used[:] = False
            cache.row_count[0] = 0
            for lo in range(0, F.shape[0] - B + 1, B):
                cs._team_q_rows(game, q, cache, F, keys, lo, lo + B, False, slots)
                n += B
        return n

    results = {}

    def timed(name, f, *a):
        f(*a[:-1], 1)  # compiles
        runs = []
        for _ in range(5):
            start = time.process_time()
            n = f(*a)
            runs.append((time.process_time() - start) / n * 1e6)
        results[name] = round(float(np.median(runs)), 3)

    timed("step: slips, dynamics, features", t_step, game, np.random.default_rng(0), states, joint, B, args.reps)
    timed("kernel step", t_kernel_step, game.params, states, joint, B, args.reps)
    timed("features", t_features, game.params, states, B, args.reps)
    timed("visited insert", t_visit, search._visited, game.resolution, feats, B, args.reps)
    timed("Q-hat, every state a miss", t_q, game, q, cache, feats, B, max(1, args.reps // 4))
    search._q_source = None  # the caches were emptied above: the next search re-exports
    print("us of process CPU a state, batches of 15:")
    print(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
