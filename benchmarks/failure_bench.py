"""Where does a planner's search lose the task? A diagnosis of its searched episodes, step by step.

For each seed the run is trained exactly as ``python -m eval paper`` trains it (the experiment's
settings, the run's seed), then its searched evaluation episodes are replayed (the same episode
seeds and search draws, so the same actions and the same success as the run's ``plan_success``).
At every team step and for every robot ``j`` it records, against a **reference** action set:

* ``admitted``: the root admitted a reference action of robot ``j`` (else the rule pruned it);
* ``rank``: Q-hat's rank of robot ``j``'s best-ranked reference action at the root (1 = its greedy);
* ``teammates``: the search modelled every teammate ``k`` with one of ``k``'s reference actions;
* ``chosen``: the search recommended a reference action.

A step whose choice misses the reference is put down to the first cause that applies: **pruned**
(no reference action admitted), **teammates** (a teammate modelled off its reference), **values**
(admitted, teammates right, yet the backed-up values preferred another action: the roll-outs and
the prior).

Before the replay, on CoopNav-3 and the door, it asks what the run's own data supports
(:func:`data_bound`): at each robot's data states, is the optimal action the greedy one of Q-hat,
and of Eq. 1 solved exactly on the same samples (its fixed point, :func:`fixed_point`)? The
second is the most any approximator fitted on those targets could rank; the gap between the two
is what the fit loses.

With ``--swap PEER`` it asks instead which part of the search carries the task
(:func:`counterfactuals`): the run's searched episodes again with every action admitted, then
also with random roll-outs, then with the Q-hat of PEER's run on the same seed, and PEER's
search with this run's Q-hat.

References: CoopNav-3 and DoorPassing, the exact optimum (:mod:`qcp_envs.optimal`; a robot's
reference actions are those of any optimal joint action); the hand-over (continuous joints, no
exact solution), the experiment's stated reference: an untrained vanilla-UCT search with the
reference's simulations (``reference:`` in eval/experiments/paper.yaml, 256 = 8x), whose actions
visited at least half as often as its most visited one are robot ``j``'s reference set.

    python -m benchmarks.failure_bench --game handover --seeds 0-3            # tuning seeds
    python -m benchmarks.failure_bench --game door --algo vanilla-uct --seeds 0-9
    python -m benchmarks.failure_bench --game door --set games.door.qcp.eps_admissible=0.5
    python -m benchmarks.failure_bench --game door --seed-set evaluation --seeds 100-119 --out d.json
    python -m benchmarks.failure_bench --game door --seeds 8-19 --swap vanilla-uct   # what carries the task

Evaluation seeds are for reporting a setting chosen elsewhere, never for choosing one.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from typing import Any

import numpy as np

from benchmarks.references import make_reference

CAUSES = ("ok", "pruned", "teammates", "values")


def fixed_point(agent, robot: int, tol: float = 1e-9, max_sweeps: int = 1000) -> tuple[dict, np.ndarray, np.ndarray]:
    """Eq. 1 solved exactly on robot ``robot``'s own data: Q-iteration over the dataset's
    transitions until it stops moving. A successor's value is the max over its actions of the
    fixed point where the data sampled that pair and of the current Q-hat where it did not (Eq. 1's
    max runs over every action); a success is absorbing, as in Eq. 1. Returns ``(state key -> row,
    Q (states, A), sampled (states, A) bool)`` over the data's distinct states: what a Q-hat that
    fitted its own targets exactly would be (a lattice game's states repeat, so a state's samples
    pool; the hand-over's continuous ones rarely do)."""
    from qcp_agents.dataset import q_learning_targets

    data, policy, A = agent.datasets[robot], agent.policy, agent.game.n_actions
    keys: dict[bytes, int] = {}
    rows = np.array([keys.setdefault(f.tobytes(), len(keys)) for f in np.ascontiguousarray(data.features)],
                    dtype=np.int64)
    successor = np.array([keys.get(f.tobytes(), -1) for f in np.ascontiguousarray(data.next_features)],
                         dtype=np.int64)
    q_hat_next = policy.values(robot, data.next_features)  # (N, A)
    counts = np.zeros((len(keys), A))
    np.add.at(counts, (rows, data.actions), 1.0)
    sampled = counts > 0
    inside = successor >= 0
    at = np.maximum(successor, 0)
    q = np.zeros((len(keys), A))
    for _ in range(max_sweeps):
        boot = np.where(inside[:, None] & sampled[at], q[at], q_hat_next).max(axis=1)
        # Eq. 1's return of every sample (alpha = 1: the target is the return itself)
        returns = q_learning_targets(data, slice(None), np.zeros(len(data)), boot, 1.0, agent.gamma)
        sums = np.zeros((len(keys), A))
        np.add.at(sums, (rows, data.actions), returns)
        new = np.where(sampled, sums / np.maximum(counts, 1.0), 0.0)
        done = float(np.abs(new - q).max()) < tol
        q = new
        if done:
            break
    return keys, q, sampled


def data_bound(agent, reference) -> dict[str, float]:
    """What the robots' own data supports, against the exact optimum (CoopNav-3, the door; ``{}``
    for a stated reference): over each robot's data states where every action was sampled, the
    share where the optimal action (a robot's part of an optimal joint action) is the greedy one of
    Q-hat (``qhat_optimal``) and of Eq. 1's exact fixed point on the same data
    (``fixed_point_optimal``, :func:`fixed_point`), and where Q-hat's greedy is the fixed point's
    (``fit``); and how many samples end the task (``data_successes``). Mean over robots."""
    from benchmarks.references import optimal_first_actions

    optimal = getattr(reference, "optimal", None)
    if optimal is None or not all(len(d) for d in agent.datasets):
        return {}
    shares = []
    for robot in range(agent.game.n_agents):
        keys, q, sampled = fixed_point(agent, robot)
        full = np.flatnonzero(sampled.all(axis=1))
        states = np.stack([np.frombuffer(k, dtype=np.float64) for k in keys])[full]
        best = optimal_first_actions(agent.game, states, robot, optimal)
        greedy_q_hat = agent.policy.values(robot, states).argmax(axis=1)
        greedy_fixed = q[full].argmax(axis=1)
        pick = np.arange(len(full))
        shares.append([len(full), best[pick, greedy_q_hat].mean(), best[pick, greedy_fixed].mean(),
                       (greedy_q_hat == greedy_fixed).mean()])
    mean = np.mean(shares, axis=0)
    return {"data_states": float(mean[0]), "qhat_optimal": float(mean[1]), "fixed_point_optimal": float(mean[2]),
            "fit": float(mean[3]), "data_successes": float(np.mean([d.next_terminal.sum() for d in agent.datasets]))}


class DataSupport:
    """How far a state is from what each robot's Q-hat was fitted on: the distance from its team
    features to the nearest state of the robot's aggregated dataset, in units of the game's state
    resolution (the key cell: 1 = the next cell over; 0 = a state the data holds)."""

    def __init__(self, agent) -> None:
        from sklearn.neighbors import KDTree

        self.scale = np.asarray(agent.game.state_resolution, dtype=np.float64)
        self.trees = [KDTree(np.unique(d.features / self.scale, axis=0)) if len(d) else None for d in agent.datasets]

    def distance(self, features: np.ndarray) -> np.ndarray:
        x = (np.asarray(features, dtype=np.float64) / self.scale)[None]
        return np.array([tree.query(x, k=1)[0][0, 0] if tree is not None else np.inf for tree in self.trees])


def diagnose_step(results, reference: np.ndarray) -> list[dict[str, Any]]:
    """One record per robot: what its search did at the root against the reference sets."""
    records = []
    for agent, result in enumerate(results):
        root = result.root
        ref = reference[agent]
        admitted = bool(ref[root.admissible].any())
        order = np.argsort(-root.prior, kind="stable")  # Q-hat's ranking, ties to the lower index
        rank = int(np.flatnonzero(ref[order])[0]) + 1
        mates = [k for k in range(len(results)) if k != agent]
        teammates = bool(all(reference[k][int(root.team_greedy[k])] for k in mates))
        chosen = bool(ref[result.root_action])
        cause = "ok" if chosen else "pruned" if not admitted else "teammates" if not teammates else "values"
        records.append({"agent": agent, "admitted": admitted, "n_admissible": int(len(root.admissible)),
                        "rank": rank, "teammates": teammates, "chosen": chosen, "cause": cause,
                        "action": int(result.root_action), "reference": np.flatnonzero(ref).tolist(),
                        "admissible": root.admissible.tolist(), "prior": np.round(root.prior, 4).tolist(),
                        "modelled": [int(a) for a in root.team_greedy]})
    return records


def diagnose_run(spec, reference, episodes: int | None = None) -> dict[str, Any]:
    """Train ``spec``'s agent as the sweep does, replay its searched episodes; per-step records and a summary."""
    import gymnasium as gym

    from eval.runs import limit_threads, plan_episode_seeds, train_agent

    limit_threads()
    start = time.perf_counter()
    env = gym.make(spec.env)
    agent, _ = train_agent(spec, env)
    trained = time.perf_counter() - start
    bound = data_bound(agent, reference)
    support = DataSupport(agent)
    play = gym.make(spec.env)
    steps, successes = [], []
    n_episodes = spec.plan_episodes if episodes is None else episodes
    for episode, seed in zip(range(n_episodes), plan_episode_seeds(spec)):
        obs, _ = play.reset(seed=int(seed))
        episode_rng = np.random.default_rng([int(seed), 1])  # the searches' draws, as evaluate_policy_episodes
        reference_rng = np.random.default_rng([int(seed), 2])  # the reference's own
        done, success, t = False, False, 0
        while not done:
            state = play.unwrapped.state
            results = agent.search(state, episode_rng)
            distance = support.distance(agent.game.features(state[None])[0])
            for record in diagnose_step(results, reference.actions(state, reference_rng)):
                steps.append({"episode": episode, "t": t, "data_distance": float(distance[record["agent"]]),
                              **record})
            joint = np.array([r.root_action for r in results], dtype=np.int64)
            obs, reward, terminated, truncated, info = play.step(joint)
            steps[-1]["reward"] = float(reward)  # the team's, on the step's last robot record
            success = success or bool(info.get("is_success", terminated))
            done = terminated or truncated
            t += 1
        successes.append(success)
    play.close()
    env.close()
    return {"seed": spec.seed, "algo": spec.algo, "game": spec.game, "plan_success": float(np.mean(successes)),
            "episodes": len(successes), "train_s": trained, "total_s": time.perf_counter() - start,
            "summary": summarize(steps), "data_bound": bound, "steps": steps}


def counterfactuals(spec, peer_spec) -> dict[str, float]:
    """Searched success of ``spec``'s trained run with one part swapped at plan time, over the
    run's own searched episodes (its episode seeds and search draws): every action admitted
    (the same Q-hat for roll-outs and teammates); that and uniformly random roll-outs; its search
    with the Q-hat of ``peer_spec``'s run (another algorithm, the same seed); and the peer's
    search with this run's Q-hat. Which swap restores (or loses) the task says whether the
    pruning at plan time, the roll-out policy or the learned values carry it."""
    import dataclasses

    import gymnasium as gym

    from eval.runs import evaluate_policy_episodes, limit_threads, plan_episode_seeds, train_agent
    from qcp_agents.compiled_search import CompiledUCTSearch
    from qcp_agents.expansion import AllActions

    limit_threads()
    seeds = plan_episode_seeds(spec)[:spec.plan_episodes]

    def success(agent) -> float:
        return float(evaluate_policy_episodes(agent, spec.env, spec.plan_episodes, seeds, mode="plan")["plan_success_rate"])

    agent, _ = train_agent(spec, gym.make(spec.env))
    peer, _ = train_agent(peer_spec, gym.make(peer_spec.env))
    out = {"own": success(agent), "peer": success(peer)}
    own_search, own_rule = agent._search, agent.rule
    for name, rule, epsilon in (("every_action", AllActions(), agent.search_config.epsilon),
                                ("every_action_random_rollouts", AllActions(), 1.0)):
        agent.rule = rule
        agent._search = CompiledUCTSearch(agent.game, dataclasses.replace(agent.search_config, epsilon=epsilon), rule)
        out[name] = success(agent)
    agent._search, agent.rule = own_search, own_rule
    agent.policy, peer.policy = peer.policy, agent.policy
    out["peer_q_hat"] = success(agent)
    out["peer_search_own_q_hat"] = success(peer)
    return out


def summarize(steps: list[dict]) -> dict[str, float]:
    """Shares over a run's robot-steps: reference admitted, Q-hat's greedy a reference action,
    teammates modelled right, reference chosen, and each cause of a miss."""
    if not steps:
        return {}
    out = {"robot_steps": len(steps),
           "admitted": float(np.mean([s["admitted"] for s in steps])),
           "qhat_greedy_ref": float(np.mean([s["rank"] == 1 for s in steps])),
           "mean_rank": float(np.mean([s["rank"] for s in steps])),
           "teammates_right": float(np.mean([s["teammates"] for s in steps])),
           "chosen_ref": float(np.mean([s["chosen"] for s in steps])),
           "mean_admissible": float(np.mean([s["n_admissible"] for s in steps]))}
    for cause in CAUSES[1:]:
        out[f"miss_{cause}"] = float(np.mean([s["cause"] == cause for s in steps]))
    return out


COLUMNS = ("seed", "plan_success", "robot_steps", "chosen_ref", "admitted", "qhat_greedy_ref", "mean_rank",
           "teammates_right", "mean_admissible", "miss_pruned", "miss_teammates", "miss_values")


def print_table(runs: list[dict], file=sys.stdout) -> None:
    print("| " + " | ".join(COLUMNS) + " |", file=file)
    print("|" + "---|" * len(COLUMNS), file=file)
    for run in runs + ([aggregate(runs)] if len(runs) > 1 else []):
        row = {"seed": run["seed"], "plan_success": run["plan_success"], **run["summary"]}
        cells = [f"{row[c]:.2f}" if isinstance(row.get(c), float) else str(row.get(c, "")) for c in COLUMNS]
        print("| " + " | ".join(cells) + " |", file=file)


BOUND_COLUMNS = ("seed", "plan_success", "data_successes", "data_states", "qhat_optimal", "fixed_point_optimal",
                 "fit")


def print_bound_table(runs: list[dict], file=sys.stdout) -> None:
    """:func:`data_bound` per seed and its mean over seeds."""
    print("| " + " | ".join(BOUND_COLUMNS) + " |", file=file)
    print("|" + "---|" * len(BOUND_COLUMNS), file=file)
    rows = [{"seed": r["seed"], "plan_success": r["plan_success"], **r["data_bound"]} for r in runs]
    if len(rows) > 1:
        rows.append({"seed": "mean", **{c: float(np.mean([r[c] for r in rows])) for c in BOUND_COLUMNS[1:]}})
    for row in rows:
        cells = [f"{row[c]:.0f}" if c in ("data_states", "data_successes") else f"{row[c]:.2f}" if isinstance(row[c], float)
                 else str(row[c]) for c in BOUND_COLUMNS]
        print("| " + " | ".join(cells) + " |", file=file)


def aggregate(runs: list[dict]) -> dict:
    """The mean over seeds (each seed weighs the same, as the claims weigh them)."""
    keys = [k for k in runs[0]["summary"]]
    return {"seed": "mean", "plan_success": float(np.mean([r["plan_success"] for r in runs])),
            "summary": {k: float(np.mean([r["summary"][k] for r in runs])) for k in keys}}


def main(argv=None) -> None:
    from eval.configs import (PAPER_CONFIG, apply_experiment_sets, load_experiment, parse_seeds, seed_sets)
    from eval.runs import plan_runs

    p = argparse.ArgumentParser(prog="python -m benchmarks.failure_bench", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--game", required=True, help="game key of the experiment (coopnav, handover, door)")
    p.add_argument("--algo", default="qcp", help="a planner of the experiment (default qcp)")
    p.add_argument("--config", default=PAPER_CONFIG, help="experiment file (default: the packaged paper.yaml)")
    p.add_argument("--seed-set", default="tuning", choices=("tuning", "evaluation"))
    p.add_argument("--seeds", default=None, help="seed indices of that set, e.g. 0-3 or 0,5 (default: its first 4)")
    p.add_argument("--episodes", type=int, default=None, help="searched episodes per seed (default: the run's)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override the experiment, "
                   "e.g. --set games.door.qcp.eps_admissible=0.5 (repeatable)")
    p.add_argument("--swap", metavar="PEER", default=None, help="instead of the step records: searched success with "
                   "parts swapped at plan time (every action admitted, random roll-outs, the Q-hat of the PEER "
                   "algorithm's run on the same seed and back; see counterfactuals)")
    p.add_argument("--out", default=None, help="write every record (steps included) to this JSON file")
    args = p.parse_args(argv)

    import qcp_envs  # noqa: F401

    config = apply_experiment_sets(load_experiment(args.config), args.set)
    allowed = seed_sets(config)[args.seed_set]
    seeds = parse_seeds(args.seeds, "--seeds") if args.seeds is not None else allowed[:4]
    if not set(seeds) <= set(allowed):
        raise SystemExit(f"--seeds {args.seeds}: not all in the {args.seed_set} set {allowed[0]}-{allowed[-1]}")
    if args.game not in config["games"]:
        raise SystemExit(f"unknown game {args.game!r}; the experiment has {list(config['games'])}")
    specs = plan_runs(config, algorithms=[args.algo], games=[args.game], seeds=seeds)
    specs.sort(key=lambda s: s.seed)
    if args.swap:
        peers = sorted(plan_runs(config, algorithms=[args.swap], games=[args.game], seeds=seeds), key=lambda s: s.seed)
        rows = []
        for spec, peer in zip(specs, peers):
            rows.append({"seed": spec.seed, **counterfactuals(spec, peer)})
            print(json.dumps(rows[-1]), flush=True)
        names = list(rows[0])
        print("\n| " + " | ".join(names) + " |\n|" + "---|" * len(names))
        for row in rows + [{"seed": "mean", **{k: float(np.mean([r[k] for r in rows])) for k in names[1:]}}]:
            print("| " + " | ".join(str(row[k]) if k == "seed" else f"{row[k]:.2f}" for k in names) + " |")
        if args.out:
            pathlib.Path(args.out).write_text(json.dumps({"game": args.game, "algo": args.algo, "peer": args.swap,
                                                           "seed_set": args.seed_set, "rows": rows}, indent=1))
        return
    reference = make_reference(config, args.game, qcp_envs.make_model(config["games"][args.game]["env"]))
    print(f"{args.algo} on {args.game}, {args.seed_set} seeds {seeds}; reference: {reference.name}"
          + (f"; --set {args.set}" if args.set else ""), flush=True)
    runs = []
    for spec in specs:
        run = diagnose_run(spec, reference, args.episodes)
        runs.append(run)
        print(f"seed {spec.seed}: plan success {run['plan_success']:.2f}, {run['summary']}, {run['data_bound']}, "
              f"{run['total_s']:.0f} s", flush=True)
    print()
    print_table(runs)
    if all(run["data_bound"] for run in runs):
        print()
        print_bound_table(runs)
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps({"game": args.game, "algo": args.algo, "sets": args.set,
                                                       "seed_set": args.seed_set, "runs": runs}, indent=1))


if __name__ == "__main__":
    main()
