"""Search speed against OpenSpiel's MCTS in the same run, and where an iteration's time goes.

    python -m benchmarks.search_bench [--quick]

1. **search**: simulations/s and model steps/s of one agent's search and of the team search (every
   agent's search from the same state, in lockstep) for Q-CP and vanilla-UCT on CoopNav-3 at the
   paper's settings (H = 4, M = 3, C = 0.7) with ``Q-hat`` after 10 iterations, next to
   OpenSpiel's pure-Python ``MCTSBot`` (its ``RandomRolloutEvaluator`` with 3 roll-outs) on the same
   planning problem (benchmarks/openspiel_coopnav.py: robot 0 plans with idle teammates, 5 % slips
   as chance nodes, the horizon plus the roll-out cap in moves), all on the same start states in one
   run. A simulation of ours expands a node, every admissible successor valued by M roll-outs; one
   of OpenSpiel's expands a node and runs M roll-outs from it: model steps/s is the like-for-like
   measure of work.
2. **iteration**: one Q-CP and one vanilla-UCT iteration at equal settings, split into refit, model
   steps (dynamics and slips), Q-hat predictions and the tree code (the rest), with the simulator
   steps each took.

OpenSpiel is optional (``pip install open_spiel``); without it its rows are left out.
"""

from __future__ import annotations

import itertools
import time

import gymnasium as gym
import numpy as np

import qcp_envs  # noqa: F401  (registers the games)
from benchmarks._cli import bench_main

GAME = "qcp/CoopNav-3-v0"


def trained(algo: str, iterations: int, n_simulations: int, seed: int = 0, **overrides):
    """An agent after ``iterations`` iterations of the experiment's CoopNav-3 settings."""
    from baselines import make_agent

    # one refit per iteration: the cadence of the measurements in docs/ (the class default until issue 25)
    agent = make_agent(algo, gym.make(GAME), seed=seed, policy_steps=5, n_simulations=n_simulations,
                       **{"learning": {"refit": "iteration"}, **overrides})
    agent.learn(agent.policy_steps * iterations)
    return agent


def time_ours(agent, states, team: bool) -> dict:
    search, policy = agent._search, agent.policy
    rng = np.random.default_rng(0)
    n_agents = policy.n_agents
    start = time.perf_counter()
    steps = 0
    for state in states:
        if team:
            results = search.run_team(state, policy, rng, agent.iteration + 1)
        else:
            results = [search.run(state, j, policy, rng, agent.iteration + 1) for j in range(n_agents)]
        steps += sum(r.simulator_steps for r in results)
    seconds = time.perf_counter() - start
    simulations = len(states) * n_agents * search.config.n_simulations
    return {"simulations_per_s": simulations / seconds, "model_steps_per_s": steps / seconds,
            "ms_per_search": 1000 * seconds / (len(states) * n_agents)}


def time_openspiel(states, n_simulations: int, max_moves: int) -> dict | None:
    try:
        import pyspiel
        from open_spiel.python.algorithms import mcts

        from benchmarks import openspiel_coopnav
    except ImportError:
        return None
    game = pyspiel.load_game(openspiel_coopnav.SHORT_NAME, {"max_moves": max_moves})
    bot = mcts.MCTSBot(game, uct_c=0.7, max_simulations=n_simulations, random_state=np.random.RandomState(0),
                       evaluator=mcts.RandomRolloutEvaluator(n_rollouts=3, random_state=np.random.RandomState(0)))
    game.model_steps = 0
    start = time.perf_counter()
    for state in states:
        game.root = state
        bot.mcts_search(game.new_initial_state())
    seconds = time.perf_counter() - start
    return {"simulations_per_s": len(states) * n_simulations / seconds, "model_steps_per_s": game.model_steps / seconds,
            "ms_per_search": 1000 * seconds / len(states)}


def search_rows(quick: bool) -> list[dict]:
    n_states = 10 if quick else 40
    rows = []
    for n_simulations in ((8,) if quick else (8, 32)):
        agents = {algo: trained(algo, 3 if quick else 10, n_simulations) for algo in ("qcp", "vanilla-uct")}
        game = agents["qcp"].game
        states = game.sample_initial_states(np.random.default_rng(1), n_states)
        cfg = agents["qcp"].search_config
        peer = time_openspiel(states, n_simulations, cfg.horizon + cfg.rollout_length)
        measured = []
        for algo, agent in agents.items():
            for team in (False, True):
                measured.append((f"{algo} ({'team, lockstep' if team else 'one agent at a time'})",
                                 time_ours(agent, states, team)))
        if peer is not None:
            measured.append(("OpenSpiel MCTSBot (Python)", peer))
        for name, m in measured:
            row = {"bench": "search", "simulations": n_simulations, "search": name, **m}
            if peer is not None:
                row["simulations_vs_openspiel"] = m["simulations_per_s"] / peer["simulations_per_s"]
                row["model_steps_vs_openspiel"] = m["model_steps_per_s"] / peer["model_steps_per_s"]
            rows.append(row)
    return rows


class _Clock:
    """Adds up the seconds spent in wrapped callables."""

    def __init__(self) -> None:
        self.seconds = 0.0

    def wrap(self, func):
        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return func(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - start
        return timed


def iteration_rows(quick: bool) -> list[dict]:
    """Split Q-CP's and vanilla-UCT's iterations: refit (the agent's own record), model steps
    (``step_batch``, the afterstates' ``dynamics`` inside predictions excluded) and Q-hat predictions
    (the team policy's computations on cache misses), the tree code the rest."""
    warmup, measured = (2, 2) if quick else (10, 5)
    rows = []
    for n_simulations, algo in itertools.product((8,) if quick else (8, 32), ("vanilla-uct", "qcp")):
        agent = trained(algo, warmup, n_simulations)
        model, policy = agent.game, agent.policy
        step_clock, predict_clock = _Clock(), _Clock()
        model.step_batch = step_clock.wrap(model.step_batch)
        policy._predict_team = predict_clock.wrap(policy._predict_team)
        wall = refit = 0.0
        steps = agent.simulator_steps
        for _ in range(measured):
            start = time.perf_counter()
            agent.learn(agent.policy_steps, reset_num_timesteps=False)
            wall += time.perf_counter() - start
            refit += agent.history[-1]["refit_time"]
        del model.step_batch, policy._predict_team
        search = wall - refit
        tree = search - step_clock.seconds - predict_clock.seconds
        rows.append({"bench": "iteration", "simulations": n_simulations, "algo": algo,
                     "s_per_iteration": wall / measured,
                     "refit": refit / wall, "model_steps": step_clock.seconds / wall,
                     "q_hat_predictions": predict_clock.seconds / wall, "tree": tree / wall,
                     "simulator_steps_per_iteration": (agent.simulator_steps - steps) / measured,
                     "expanded_states_per_iteration": np.mean([h["new_states"] for h in agent.history[-measured:]])})
    for row in rows:
        vanilla = next(r for r in rows if r["algo"] == "vanilla-uct" and r["simulations"] == row["simulations"])
        row["time_vs_vanilla"] = row["s_per_iteration"] / vanilla["s_per_iteration"]
        row["simulator_steps_vs_vanilla"] = row["simulator_steps_per_iteration"] / vanilla["simulator_steps_per_iteration"]
    return rows


def run(quick: bool = False) -> list[dict]:
    return search_rows(quick) + iteration_rows(quick)


def print_table(rows: list[dict]) -> None:
    from benchmarks._cli import markdown_tables

    markdown_tables(rows)


def main(argv=None) -> None:
    bench_main(__doc__, run, print_table, argv)


if __name__ == "__main__":
    main()
