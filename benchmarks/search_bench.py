"""Search speed against OpenSpiel's MCTS in the same run, and where an iteration's time goes.

    python -m benchmarks.search_bench [--quick]

1. **search**: simulations/s and model steps/s of the team search (every agent's search from the
   same state) for Q-CP, vanilla-UCT and qcp-paper (GMR) on CoopNav-3 at the experiment's settings (H = 4, M = 3,
   C = 0.7, 32 simulations) with ``Q-hat`` after 10 iterations, each state searched with an empty
   Q-hat cache (as after the refit of every team step), by the compiled search the planners use
   (:mod:`qcp_agents.compiled_search`) and by the Python reference (:class:`~qcp_agents.uct.UCTSearch`,
   the search of the run of record before it: ``speedup`` is the ratio of the two, same run, same
   states, same results, each on one thread: the compiled search runs on one core, and the
   reference's numpy would otherwise take a second BLAS thread). Beside them, on the same machine
   in the same run:

   * OpenSpiel's C++ ``MCTSBot`` and its pure-Python ``MCTSBot`` on tic-tac-toe (the game in C++,
     3 random roll-outs per leaf, C = 0.7, the same simulations): the floor of a game's cost per
     step, so the ratios against them bound how far our search is from a compiled MCTS;
   * OpenSpiel's Python ``MCTSBot`` on our own planning problem (benchmarks/openspiel_coopnav.py:
     robot 0 plans with idle teammates, 5 % slips as chance nodes, the horizon plus the roll-out
     cap in moves): model steps/s is the like-for-like measure of work there (a simulation of ours
     expands a node whose every admissible successor gets M roll-outs; one of OpenSpiel's runs M
     roll-outs from one leaf).
2. **iteration**: one Q-CP and one vanilla-UCT iteration at equal settings, split into refit, model
   steps (dynamics and slips), Q-hat predictions and the tree code (the rest), with the simulator
   steps each took (the Python search's split: the compiled one does all three in one call).
3. **refit**: one refit of Q-CP's team policy as after every team step (what the iteration rows
   show the compiled planners spend most of their time on), with the rate of its arithmetic.

OpenSpiel is optional (``pip install open_spiel``, in the ``bench`` extra); without it its rows
are left out.
"""

from __future__ import annotations

import itertools
import time

import gymnasium as gym
import numpy as np

import qcp_envs  # noqa: F401  (registers the games)
from benchmarks._cli import bench_main, one_thread

GAME = "qcp/CoopNav-3-v0"


def trained(algo: str, iterations: int, n_simulations: int, seed: int = 0, game: str = GAME, **overrides):
    """An agent after ``iterations`` iterations of the experiment's CoopNav-3 settings (or ``game``'s)."""
    from baselines import make_agent

    # one refit per iteration: the cadence of the measurements in docs/ (the class default until issue 25)
    agent = make_agent(algo, gym.make(game), seed=seed, policy_steps=5, n_simulations=n_simulations,
                       **{"learning": {"refit": "iteration"}, **overrides})
    agent.learn(agent.policy_steps * iterations)
    return agent


def time_ours(search, policy, states, iteration: int) -> dict:
    """The team search of every state, each with empty Q-hat caches (the policy's and the compiled
    search's), as after a refit."""
    rng = np.random.default_rng(0)
    steps = 0
    start = time.perf_counter()
    for state in states:
        policy._cache.clear()
        if hasattr(search, "_q_source"):
            search._q_source = None  # the compiled search re-exports the networks and empties its caches
        steps += sum(r.simulator_steps for r in search.run_team(state, policy, rng, iteration))
    seconds = time.perf_counter() - start
    simulations = len(states) * policy.n_agents * search.config.n_simulations
    return {"simulations_per_s": simulations / seconds, "model_steps_per_s": steps / seconds,
            "ms_per_search": 1000 * seconds / (len(states) * policy.n_agents)}


def _import_docs_game() -> None:
    """Import the game modules of docs/planning_model.md (Rendezvous, and its compiled kernel),
    written to a temporary folder as a user would save them: a third-party game, outside the package."""
    import pathlib
    import re
    import sys
    import tempfile

    if "rendezvous_fast_v0" in sys.modules:
        return
    text = (pathlib.Path(__file__).resolve().parent.parent / "docs" / "planning_model.md").read_text(encoding="utf-8")
    folder = tempfile.mkdtemp(prefix="qcp_docs_game_")
    for body in re.findall(r"```python\n(.*?)```", text, flags=re.S):
        name = re.match(r"# (\w+)\.py\b", body)
        if name:
            pathlib.Path(folder, name.group(1) + ".py").write_text(body, encoding="utf-8")
    sys.path.insert(0, folder)
    import rendezvous_fast_v0  # noqa: F401  (registers my/RendezvousFast-v0)


def time_openspiel_coopnav(states, n_simulations: int, max_moves: int) -> dict | None:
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


def _tic_tac_toe_states(n: int) -> list:
    """``n`` tic-tac-toe positions after 0-3 random moves (seeded)."""
    import pyspiel

    game = pyspiel.load_game("tic_tac_toe")
    rng = np.random.default_rng(0)
    states = []
    for i in range(n):
        state = game.new_initial_state()
        for _ in range(i % 4):
            state.apply_action(int(rng.choice(state.legal_actions())))
        states.append(state)
    return states


def time_tic_tac_toe(n_simulations: int, n_states: int) -> dict[str, dict]:
    """OpenSpiel's C++ and Python MCTSBot on tic-tac-toe: simulations/s ({} without OpenSpiel)."""
    try:
        import pyspiel
        from open_spiel.python.algorithms import mcts
    except ImportError:
        return {}
    game = pyspiel.load_game("tic_tac_toe")
    states = _tic_tac_toe_states(n_states)
    cpp = pyspiel.MCTSBot(game, pyspiel.RandomRolloutEvaluator(3, 0), 0.7, n_simulations, 1000, False, 0, False)
    python = mcts.MCTSBot(game, 0.7, n_simulations, mcts.RandomRolloutEvaluator(3, np.random.RandomState(0)),
                          random_state=np.random.RandomState(0))
    out = {}
    for name, search, repeats in (("OpenSpiel MCTSBot (C++), tic-tac-toe", cpp.step, 20),
                                  ("OpenSpiel MCTSBot (Python), tic-tac-toe", python.mcts_search, 1)):
        start = time.perf_counter()
        for _ in range(repeats):
            for state in states:
                search(state)
        seconds = time.perf_counter() - start
        out[name] = {"simulations_per_s": repeats * len(states) * n_simulations / seconds,
                     "ms_per_search": 1000 * seconds / (repeats * len(states))}
    return out


def search_rows(quick: bool) -> list[dict]:
    """The search rows (1. above), every search and peer on one BLAS and torch thread, as the
    compiled search runs."""
    with one_thread():
        return _search_rows(quick)


def _search_rows(quick: bool) -> list[dict]:
    from baselines import make_agent
    from qcp_agents.uct import UCTSearch

    n_states = 10 if quick else 40
    n_simulations = 8 if quick else 32
    rows = []
    # qcp-paper: the paper's GMR per action (GMMPolicy), whose Q-hat the compiled search computes too
    agents = {algo: trained(algo, 3 if quick else 10, n_simulations) for algo in ("qcp", "vanilla-uct", "qcp-paper")}
    game = agents["qcp"].game
    states = game.sample_initial_states(np.random.default_rng(1), n_states)
    cfg = agents["qcp"].search_config
    measured = []
    for algo, agent in agents.items():
        compiled = agent._search
        python = UCTSearch(agent.game, agent.search_config, agent.rule)
        assert compiled.compiles(agent.policy, agent.iteration + 1)
        time_ours(compiled, agent.policy, states[:2], agent.iteration + 1)  # loads the compiled kernel
        fast = time_ours(compiled, agent.policy, states, agent.iteration + 1)
        slow = time_ours(python, agent.policy, states, agent.iteration + 1)
        measured.append((f"{algo}, compiled (team)", {**fast, "speedup": fast["simulations_per_s"] / slow["simulations_per_s"]}))
        measured.append((f"{algo}, Python reference (team)", slow))
    # the hand-over: vanilla-UCT, and Q-CP with the experiment's data-support test (a KD-tree walk)
    for algo, kwargs in (("vanilla-uct", {}), ("qcp", {"policy_kwargs": {"support_radius": 0.3}})):
        hand_over = make_agent(algo, gym.make("qcp/YoubotHandover-v0"), seed=0, policy_steps=10,
                               n_simulations=n_simulations, learning={"samples": "tree"}, **kwargs)
        hand_over.learn(20)
        assert hand_over._search.compiles(hand_over.policy, hand_over.iteration + 1)
        ho_states = hand_over.game.sample_initial_states(np.random.default_rng(1), 4 if quick else 10)
        fast = time_ours(hand_over._search, hand_over.policy, ho_states, hand_over.iteration + 1)
        slow = time_ours(UCTSearch(hand_over.game, hand_over.search_config, hand_over.rule), hand_over.policy,
                         ho_states, hand_over.iteration + 1)
        label = algo + (", support_radius 0.3" if kwargs else "")
        measured.append((f"{label}, compiled (team), handover", {**fast, "speedup": fast["simulations_per_s"]
                                                                / slow["simulations_per_s"]}))
        measured.append((f"{label}, Python reference (team), handover", slow))
    # a registered third-party game with its own kernel (docs/planning_model.md, "A compiled kernel")
    _import_docs_game()
    for algo in ("vanilla-uct", "qcp"):
        third = trained(algo, 3 if quick else 10, n_simulations, game="my/RendezvousFast-v0")
        assert third._search.compiles(third.policy, third.iteration + 1)
        r_states = third.game.sample_initial_states(np.random.default_rng(1), n_states)
        time_ours(third._search, third.policy, r_states[:2], third.iteration + 1)  # loads the compiled kernel
        fast = time_ours(third._search, third.policy, r_states, third.iteration + 1)
        slow = time_ours(UCTSearch(third.game, third.search_config, third.rule), third.policy, r_states,
                         third.iteration + 1)
        measured.append((f"{algo}, compiled (team), third-party Rendezvous", {**fast, "speedup": fast["simulations_per_s"]
                                                                             / slow["simulations_per_s"]}))
        measured.append((f"{algo}, Python reference (team), third-party Rendezvous", slow))
    peers = time_tic_tac_toe(n_simulations, n_states)
    coopnav = time_openspiel_coopnav(states, n_simulations, cfg.horizon + cfg.rollout_length)
    if coopnav is not None:
        peers["OpenSpiel MCTSBot (Python), our CoopNav-3 problem"] = coopnav
    measured.extend(peers.items())
    cpp = peers.get("OpenSpiel MCTSBot (C++), tic-tac-toe")
    py_ttt = peers.get("OpenSpiel MCTSBot (Python), tic-tac-toe")
    for name, m in measured:
        row = {"bench": "search", "simulations": n_simulations, "search": name, **m}
        if cpp is not None:
            row["vs_cpp_mctsbot_ttt"] = m["simulations_per_s"] / cpp["simulations_per_s"]
            row["vs_python_mctsbot_ttt"] = m["simulations_per_s"] / py_ttt["simulations_per_s"]
        if coopnav is not None and "model_steps_per_s" in m:
            row["model_steps_vs_openspiel_coopnav"] = m["model_steps_per_s"] / coopnav["model_steps_per_s"]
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
    """Split Q-CP's and vanilla-UCT's iterations (the experiment's CoopNav-3 settings, one refit
    per team step): refit (the agent's own record) and search, with the compiled search and with
    the Python reference; for the Python one the search splits further into model steps
    (``step_batch``, the afterstates' ``dynamics`` inside predictions excluded), Q-hat predictions
    (the team policy's computations on cache misses) and the tree code (the rest)."""
    from qcp_agents.uct import UCTSearch

    warmup, measured = (2, 2) if quick else (10, 5)
    rows = []
    for n_simulations, algo, search in itertools.product((8,) if quick else (32,), ("vanilla-uct", "qcp"),
                                                         ("compiled", "python")):
        agent = trained(algo, warmup, n_simulations, learning={"refit": "step"})
        if search == "python":
            agent._search = UCTSearch(agent.game, agent.search_config, agent.rule)
        model, policy = agent.game, agent.policy
        step_clock, predict_clock = _Clock(), _Clock()
        model.step_batch = step_clock.wrap(model.step_batch)
        policy._predict_team = predict_clock.wrap(policy._predict_team)
        wall = refit = 0.0
        steps = agent.simulator_transitions
        for _ in range(measured):
            start = time.perf_counter()
            agent.learn(agent.policy_steps, reset_num_timesteps=False)
            wall += time.perf_counter() - start
            refit += agent.history[-1]["refit_time"]
        del model.step_batch, policy._predict_team
        row = {"bench": "iteration", "simulations": n_simulations, "algo": algo, "search": search,
               "s_per_iteration": wall / measured, "refit": refit / wall, "search_share": (wall - refit) / wall}
        if search == "python":
            tree = wall - refit - step_clock.seconds - predict_clock.seconds
            row.update(model_steps=step_clock.seconds / wall, q_hat_predictions=predict_clock.seconds / wall,
                       tree=tree / wall)
        row.update(simulator_steps_per_iteration=(agent.simulator_transitions - steps) / measured,
                   expanded_states_per_iteration=np.mean([h["new_expanded_states"] for h in agent.history[-measured:]]))
        rows.append(row)
    for row in rows:
        vanilla = next(r for r in rows if r["algo"] == "vanilla-uct" and r["search"] == row["search"])
        python = next(r for r in rows if r["algo"] == row["algo"] and r["search"] == "python")
        row["time_vs_vanilla"] = row["s_per_iteration"] / vanilla["s_per_iteration"]
        row["time_vs_python_search"] = row["s_per_iteration"] / python["s_per_iteration"]
        row["simulator_steps_vs_vanilla"] = row["simulator_steps_per_iteration"] / vanilla["simulator_steps_per_iteration"]
    return rows


def refit_rows(quick: bool) -> list[dict]:
    """One refit of Q-CP's team policy as a planner does it after every team step (every robot's
    ensemble on its whole dataset, warm-started: ``warm_steps`` Adam steps of ``batch_size`` rows
    per member, all members in one batched network), with the arithmetic that costs: a training
    step is counted as 3x the forward pass's multiply-adds (the forward, and the backward's two
    products per layer), 2 flops each."""
    agent = trained("qcp", 3 if quick else 10, 8 if quick else 32)
    policy = agent.policy
    jobs = [(j, d.features, d.actions, d.targets) for j, d in enumerate(agent.datasets)]
    policy.fit_all(jobs)  # warm: the next fits start from fitted networks, as in a run
    repeats = 3 if quick else 20
    start = time.perf_counter()
    for _ in range(repeats):
        policy.fit_all(jobs)
    seconds = (time.perf_counter() - start) / repeats
    q = policy.q_functions[0]
    sizes = (q.n_features, *q.hidden, q.n_actions)
    rows_per_step = min(q.batch_size, min(len(d) for d in agent.datasets))
    members = len(policy.q_functions) * q.n_ensemble
    macs = members * rows_per_step * sum(i * o for i, o in zip(sizes[:-1], sizes[1:]))
    steps = q.warm_steps
    return [{"bench": "refit", "members": members, "rows_per_step": rows_per_step, "layers": "x".join(map(str, sizes)),
             "adam_steps": steps, "ms_per_refit": 1000 * seconds, "ms_per_adam_step": 1000 * seconds / steps,
             "gflop_per_s": 2 * 3 * macs * steps / seconds / 1e9}]


def run(quick: bool = False) -> list[dict]:
    return search_rows(quick) + iteration_rows(quick) + refit_rows(quick)


def print_table(rows: list[dict]) -> None:
    from benchmarks._cli import markdown_tables

    markdown_tables(rows)


def main(argv=None) -> None:
    bench_main(__doc__, run, print_table, argv)


if __name__ == "__main__":
    main()
