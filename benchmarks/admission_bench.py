"""What Q-CP's admissibility rule does: each choice of docs/algorithm.md against vanilla-UCT on the
same budget, CoopNav-3 (seeds in parallel, 2 processes).

For each configuration: the states expanded per iteration relative to vanilla-UCT's (means over
seeds per iteration; the mean and the largest ratio over iterations 2.., iteration 1 admits every
action while ``Q-hat = 0``), the normalized reward over the last 10 iterations, simulator steps,
how well ``argmax Q-hat`` ranks (benchmarks.ranking_bench: agreement with robot j's exact best
one-step action, mean over robots), and the success rates of the final agent's greedy policy
(``predict``, 20 episodes) and of its searches (``plan``, 6 episodes), and the refit's share of
the iterations' wall time (two runs share the 2 cores: a rough figure).

    python -m benchmarks.admission_bench [--quick]
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing

import numpy as np

from benchmarks._cli import bench_main

GAME = "qcp/CoopNav-3-v0"
#: name -> (algorithm, overrides)
CONFIGS = {
    "vanilla-UCT": ("vanilla-uct", {}),
    "Q-CP (defaults)": ("qcp", {}),
    "Q-CP, each action admitted at random": ("qcp", {"admission": {"random_admission": "each"}}),
    "Q-CP, linear lambda (+0.01 / iteration)": ("qcp", {"admission": {"lambda_schedule": "linear"}}),
    "Q-CP, the paper's lambda * max bar": ("qcp", {"admission": {"threshold": "max"}}),
    "Q-CP, delta from the approximator's variance": ("qcp", {"policy_kwargs": {"action_variance": "approximator"}}),
    "Q-CP, delta = sigma^2 itself": ("qcp", {"admission": {"delta": "variance"}}),
    "Q-CP, 50 warm Adam steps per refit": ("qcp", {"policy_kwargs": {"warm_steps": 50}}),
    "Q-CP with Q-hat = 0 (qcp-q0)": ("qcp-q0", {}),
}


def _episodes(agent, mode: str, n: int) -> float:
    import gymnasium as gym

    env = gym.make(GAME)
    successes = 0
    for k in range(n):
        obs, _ = env.reset(seed=10_000 + k)
        rng = np.random.default_rng(k)
        done, success = False, False
        while not done:
            act = agent.plan(env.unwrapped.state, rng=rng) if mode == "plan" else agent.predict(obs, deterministic=True)[0]
            obs, _, terminated, truncated, info = env.step(act)
            success = success or bool(info.get("is_success", terminated))
            done = terminated or truncated
        successes += success
    return successes / n


def one_run(job: tuple) -> dict:
    name, seed, iterations, n_simulations = job
    import gymnasium as gym

    import qcp_envs  # noqa: F401
    from baselines import make_agent
    from benchmarks.ranking_bench import agreement, exact_one_step

    algo, overrides = CONFIGS[name]
    # one refit per iteration: the cadence of the measurements in docs/ (the class default until issue 25)
    agent = make_agent(algo, gym.make(GAME), seed=seed, policy_steps=5, n_simulations=n_simulations,
                       **{"learning": {"refit": "iteration"}, **overrides})
    agent.learn(agent.policy_steps * iterations)
    game = agent.game
    test = game.features(game.sample_initial_states(np.random.default_rng(3), 1000))
    agree = np.mean([agreement(agent.policy.q_values(j, test)[0], exact_one_step(game, test, j))
                     for j in range(game.n_agents)])
    return {"name": name, "seed": seed, "expanded": [h["new_expanded_states"] for h in agent.history],
            "reward": [h["normalized_reward"] for h in agent.history], "simulator_transitions": agent.simulator_transitions,
            "agreement": float(agree), "predict": _episodes(agent, "predict", 20), "plan": _episodes(agent, "plan", 6),
            "refit_share": sum(h["refit_time"] for h in agent.history) / sum(h["iteration_time"] for h in agent.history)}


def run(quick: bool = False) -> list[dict]:
    seeds, iterations, n_simulations = (1, 3, 8) if quick else (4, 25, 32)
    names = list(CONFIGS)[:3] if quick else list(CONFIGS)
    jobs = [(name, seed, iterations, n_simulations) for name in names for seed in range(seeds)]
    with cf.ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
        results = list(pool.map(one_run, jobs))
    by_name = {name: [r for r in results if r["name"] == name] for name in names}
    vanilla = np.mean([r["expanded"] for r in by_name["vanilla-UCT"]], axis=0)
    rows = []
    for name, runs in by_name.items():
        ratio = np.mean([r["expanded"] for r in runs], axis=0) / vanilla
        rows.append({
            "bench": "admission", "configuration": name, "seeds": len(runs),
            "expanded / vanilla, mean over it. 2+": float(ratio[1:].mean()),
            "largest, it. 2+": float(ratio[1:].max()),
            "reward, last 10 it.": float(np.mean([r["reward"][-10:] for r in runs])),
            "simulator transitions / vanilla": float(
                np.mean([r["simulator_transitions"] for r in runs])
                / np.mean([r["simulator_transitions"] for r in by_name["vanilla-UCT"]])),
            "argmax Q-hat agreement": float(np.mean([r["agreement"] for r in runs])),
            "success by predict": float(np.mean([r["predict"] for r in runs])),
            "success by plan": float(np.mean([r["plan"] for r in runs])),
            "refit share of an iteration": float(np.mean([r["refit_share"] for r in runs])),
            "ratio by iteration": [round(float(x), 2) for x in ratio],
        })
    return rows


def print_table(rows: list[dict]) -> None:
    from benchmarks._cli import markdown_tables

    markdown_tables(rows, exclude=("ratio by iteration",))
    print("\nexpanded / vanilla by iteration:")
    for row in rows:
        print(f"- {row['configuration']}: {row['ratio by iteration']}")


def main(argv=None) -> None:
    bench_main(__doc__, run, print_table, argv)


if __name__ == "__main__":
    main()
