"""Search speed: nodes created per second, simulator steps per second, and the wall time of a Q-CP
iteration next to vanilla-UCT's on the same budget (same T, simulations, roll-outs), with where
the time goes (searches vs refits).

    python -m benchmarks.search_bench [--quick]
"""

from __future__ import annotations

import time

import gymnasium as gym

import qcp_envs  # noqa: F401  (registers the games)
from benchmarks._cli import bench_main

GAMES = {"qcp/CoopNav-3-v0": {}, "qcp/DoorPassing-v0": {}}


def measure(algo: str, env_id: str, warmup: int, iterations: int, **overrides) -> dict:
    """Run ``warmup`` iterations (so Q-hat is trained and the dataset non-trivial), then time
    ``iterations`` more, splitting each into refit time and search (+ execution) time."""
    from baselines import make_agent

    agent = make_agent(algo, gym.make(env_id), seed=0, **{"n_steps": 10, "n_simulations": 16, **overrides})
    agent.learn(agent.n_steps * warmup)
    wall = fits = 0.0
    steps_before = agent.simulator_steps
    nodes = 0
    for _ in range(iterations):
        start = time.perf_counter()
        agent.learn(agent.n_steps, reset_num_timesteps=False)
        wall += time.perf_counter() - start
        fits += agent.history[-1]["refit_time"]
        nodes += agent.history[-1]["nodes_expanded"]
    search = wall - fits
    sim_steps = agent.simulator_steps - steps_before
    return {
        "bench": "search", "env": env_id, "algo": algo,
        "iteration_s": wall / iterations, "refit_s": fits / iterations, "search_s": search / iterations,
        "sim_steps_per_s": sim_steps / max(search, 1e-9),
        "nodes_per_s": nodes / max(search, 1e-9) if nodes else float("nan"),
        "explored_states": agent.history[-1]["explored_states"],
    }


def run(quick: bool = False) -> list[dict]:
    warmup, iterations = (2, 2) if quick else (10, 5)
    rows = []
    games = ["qcp/CoopNav-3-v0"] if quick else list(GAMES)
    for env_id in games:
        pair = [measure(algo, env_id, warmup, iterations, **GAMES[env_id]) for algo in ("vanilla-uct", "qcp")]
        for row in pair:
            row["iteration_vs_vanilla"] = row["iteration_s"] / pair[0]["iteration_s"]
        rows.extend(pair)
    return rows


def print_table(rows: list[dict]) -> None:
    print("| env | algo | s / iteration | refits | searches | x vanilla-UCT | sim steps/s | nodes/s | explored |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['env']} | {r['algo']} | {r['iteration_s']:.2f} | {r['refit_s']:.2f} | {r['search_s']:.2f} | "
              f"{r['iteration_vs_vanilla']:.2f} | {r['sim_steps_per_s']:,.0f} | {r['nodes_per_s']:,.0f} | "
              f"{r['explored_states']:,} |")


def main(argv=None) -> None:
    bench_main(__doc__, run, print_table, argv)


if __name__ == "__main__":
    main()
