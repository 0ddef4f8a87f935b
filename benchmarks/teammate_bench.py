"""What the learned values do inside a search that Q-CP's pruning does not: the teammate model,
the roll-out policy and the prior.

Every planner of the loop (vanilla-UCT included) uses its learned ``Q-hat`` three ways besides
admission: teammates act greedily on it inside the tree (ties to the lowest index), every robot
acts epsilon-greedily on it in the roll-outs, and it enters each node's action values as a
virtual visit (the prior). With ``Q-hat = 0`` (the ``qcp-q0`` ablation) all three become fixed
rules: every teammate takes action 0 throughout the tree (the door's ``noop``, the hand-over's
``arm-up``), every roll-out robot takes action 0 but for the epsilon draws, and every prior is 0.

This bench trains a planner's runs exactly as ``python -m eval paper`` does (tuning seeds), then
replays its searched evaluation episodes (the run's episode seeds) with the three parts set one
at a time from a list of models, so that the part that carries (or loses) the task shows:

* ``teammates``: ``q-hat`` (greedy on the run's Q-hat), ``first`` (action 0: what Q-hat = 0
  gives), ``idle`` (the game's idle action, where it has one), ``random`` (a uniform action per
  node, drawn once when the node is expanded);
* ``rollouts``: ``q-hat`` (epsilon-greedy on Q-hat), ``first`` (epsilon-greedy on Q-hat = 0),
  ``idle``, ``random`` (uniform);
* ``prior``: ``q-hat`` or ``zero``.

The replays run the readable Python search (:class:`~qcp_agents.uct.UCTSearch`), one robot's
search at a time, through a team policy that answers the search's questions with the chosen
models (:class:`ModelledTeam`); the run's own rule (admission) is kept.

    python -m benchmarks.teammate_bench --game handover --algo vanilla-uct --seeds 0-9
    python -m benchmarks.teammate_bench --game door --algo vanilla-uct --seeds 0-4 --variants own,first-all
    python -m benchmarks.teammate_bench --game handover --algo qcp --seeds 0-9 --out t.json

Evaluation seeds are refused: this is for finding a mechanism, and a mechanism chosen here is
then measured on tuning seeds in the full loop before it enters an experiment.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time
from typing import Any

import numpy as np

MODELS = ("q-hat", "first", "idle", "random")
#: name -> (teammates, rollouts, prior); "own" is the agent's own (compiled) search, unchanged
VARIANTS: dict[str, tuple[str, str, str]] = {
    "python": ("q-hat", "q-hat", "q-hat"),
    "teammates-first": ("first", "q-hat", "q-hat"),
    "teammates-idle": ("idle", "q-hat", "q-hat"),
    "teammates-random": ("random", "q-hat", "q-hat"),
    "rollouts-first": ("q-hat", "first", "q-hat"),
    "rollouts-idle": ("q-hat", "idle", "q-hat"),
    "rollouts-random": ("q-hat", "random", "q-hat"),
    "prior-zero": ("q-hat", "q-hat", "zero"),
    "first-all": ("first", "first", "zero"),
    "idle-all": ("idle", "idle", "zero"),
    "random-all": ("random", "random", "zero"),
    "teammates-first-rollouts-random": ("first", "random", "zero"),
    "teammates-random-rollouts-first": ("random", "first", "zero"),
}


class ModelledTeam:
    """A team policy for one robot's search (``agent``) that answers the search's questions with
    fixed models in place of the learned ones where asked (see the module docstring). The search
    reads ``all_q_values`` at each new node (the searching robot's row: its prior and admission;
    the others': the teammates' greedy moves) and ``epsilon_greedy`` in the roll-outs."""

    def __init__(self, policy, game, agent: int, teammates: str, rollouts: str, prior: str,
                 rng: np.random.Generator) -> None:
        for name, value in (("teammates", teammates), ("rollouts", rollouts)):
            if value not in MODELS:
                raise ValueError(f"{name} model must be one of {MODELS}, got {value!r}")
            if value == "idle" and game.idle_action is None:
                raise ValueError(f"{type(game).__name__} has no idle action: no '{name}=idle' model")
        if prior not in ("q-hat", "zero"):
            raise ValueError(f"prior must be 'q-hat' or 'zero', got {prior!r}")
        self.policy, self.game, self.agent = policy, game, agent
        self.teammates, self.rollouts, self.prior = teammates, rollouts, prior
        self.rng = rng  # the models' own draws (random teammates), apart from the search's
        self.n_agents, self.n_actions = policy.n_agents, policy.n_actions

    def _fixed(self, model: str) -> int:
        return 0 if model == "first" else int(self.game.idle_action)

    def all_q_values(self, features):
        mean, var = self.policy.all_q_values(features)
        mean, var = mean.copy(), var.copy()
        mates = [k for k in range(self.n_agents) if k != self.agent]
        if self.teammates != "q-hat":  # a preference whose argmax is the model's action
            for k in mates:
                mean[:, k] = 0.0
                if self.teammates == "random":
                    mean[np.arange(len(mean)), k, self.rng.integers(0, self.n_actions, len(mean))] = 1.0
                else:
                    mean[:, k, self._fixed(self.teammates)] = 1.0
        if self.prior == "zero":  # Q-hat = 0 for the searching robot: no prior, every action admitted
            mean[:, self.agent] = 0.0
            var[:, self.agent] = np.inf
        return mean, var

    def all_q_means(self, features):
        return self.all_q_values(features)[0]

    def epsilon_greedy(self, features, rng, epsilon):
        if self.rollouts == "q-hat":
            return self.policy.epsilon_greedy(features, rng, epsilon)
        shape = (len(features), self.n_agents)
        if self.rollouts == "random":
            return rng.integers(0, self.n_actions, shape)
        actions = np.full(shape, self._fixed(self.rollouts), dtype=np.int64)
        explore = rng.random(shape) < epsilon  # as QPolicy.epsilon_greedy draws them
        if explore.any():
            actions = np.where(explore, rng.integers(0, self.n_actions, shape), actions)
        return actions


def searched_success(agent, spec, variant: str | None) -> dict[str, float]:
    """Success and mean per-step reward of ``spec``'s searched episodes acted by the trained
    ``agent``: with its own search (``variant=None``), or each robot's Python search through a
    :class:`ModelledTeam` of ``VARIANTS[variant]``."""
    import gymnasium as gym

    from eval.runs import evaluate_policy_episodes, plan_episode_seeds
    from qcp_agents.uct import UCTSearch

    seeds = plan_episode_seeds(spec)[:spec.plan_episodes]
    if variant is None:
        out = evaluate_policy_episodes(agent, spec.env, spec.plan_episodes, seeds, mode="plan")
        return {"success": out["plan_success_rate"], "reward": out["plan_reward"]}
    teammates, rollouts, prior = VARIANTS[variant]
    search = UCTSearch(agent.game, agent.search_config, agent.rule)
    env = gym.make(spec.env)
    successes, rewards = [], []
    try:
        for seed in seeds:
            env.reset(seed=int(seed))
            episode_rng = np.random.default_rng([int(seed), 1])
            model_rng = np.random.default_rng([int(seed), 3])
            teams = [ModelledTeam(agent.policy, agent.game, j, teammates, rollouts, prior, model_rng)
                     for j in range(agent.game.n_agents)]
            done, success, total, n = False, False, 0.0, 0
            while not done:
                state = env.unwrapped.state
                joint = np.array([search.run(state, j, teams[j], episode_rng, agent.iteration + 1).root_action
                                  for j in range(agent.game.n_agents)], dtype=np.int64)
                _, reward, terminated, truncated, info = env.step(joint)
                total += float(reward)
                n += 1
                success = success or bool(info.get("is_success", terminated))
                done = terminated or truncated
            successes.append(success)
            rewards.append(total / max(n, 1))
    finally:
        env.close()
    return {"success": float(np.mean(successes)), "reward": float(np.mean(rewards))}


def measure(spec, variants: list[str]) -> dict[str, Any]:
    import gymnasium as gym

    from eval.runs import limit_threads, train_agent

    limit_threads()
    start = time.perf_counter()
    agent, _ = train_agent(spec, gym.make(spec.env))
    row: dict[str, Any] = {"seed": spec.seed}
    for variant in variants:
        if variant != "own" and agent.game.idle_action is None and "idle" in VARIANTS[variant]:
            continue
        result = searched_success(agent, spec, None if variant == "own" else variant)
        row[f"{variant}:success"], row[f"{variant}:reward"] = result["success"], result["reward"]
    row["seconds"] = time.perf_counter() - start
    return row


def main(argv=None) -> None:
    from eval.configs import PAPER_CONFIG, apply_experiment_sets, load_experiment, parse_seeds, seed_sets
    from eval.runs import plan_runs

    p = argparse.ArgumentParser(prog="python -m benchmarks.teammate_bench", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--game", required=True, help="game key of the experiment (coopnav, handover, door)")
    p.add_argument("--algo", default="vanilla-uct", help="a planner of the experiment (default vanilla-uct)")
    p.add_argument("--config", default=PAPER_CONFIG, help="experiment file (default: the packaged paper.yaml)")
    p.add_argument("--seeds", default="0-3", help="tuning seed indices, e.g. 0-9 (default 0-3)")
    p.add_argument("--variants", default=",".join(["own", *VARIANTS]),
                   help=f"comma-separated, from own,{','.join(VARIANTS)} (default: all)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override the experiment")
    p.add_argument("--out", default=None, help="write the rows to this JSON file")
    args = p.parse_args(argv)

    import qcp_envs  # noqa: F401

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    unknown = [v for v in variants if v != "own" and v not in VARIANTS]
    if unknown:
        raise SystemExit(f"--variants: unknown {unknown}; choose from own,{','.join(VARIANTS)}")
    config = apply_experiment_sets(load_experiment(args.config), args.set)
    seeds = parse_seeds(args.seeds, "--seeds")
    tuning = seed_sets(config)["tuning"]
    if not set(seeds) <= set(tuning):
        raise SystemExit(f"--seeds {args.seeds}: only tuning seeds ({tuning[0]}-{tuning[-1]}) are measured here")
    if args.game not in config["games"]:
        raise SystemExit(f"unknown game {args.game!r}; the experiment has {list(config['games'])}")
    specs = sorted(plan_runs(config, algorithms=[args.algo], games=[args.game], seeds=seeds), key=lambda s: s.seed)
    rows = []
    for spec in specs:
        rows.append(measure(spec, variants))
        print(json.dumps(rows[-1]), flush=True)
    names = [k for k in rows[0] if k.endswith(":success")]
    print(f"\n{args.algo} on {args.game}, tuning seeds {seeds}, {specs[0].plan_episodes} searched episodes each\n")
    print("| variant | teammates | roll-outs | prior | success | reward |\n|---|---|---|---|---|---|")
    for name in names:
        variant = name.split(":")[0]
        parts = ("(its own search)",) * 3 if variant == "own" else VARIANTS[variant]
        success = np.mean([r[name] for r in rows if name in r])
        reward = np.mean([r[f"{variant}:reward"] for r in rows if name in r])
        print(f"| {variant} | {' | '.join(parts)} | {success:.2f} | {reward:.3f} |")
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps({"game": args.game, "algo": args.algo, "seeds": seeds,
                                                       "sets": args.set, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
