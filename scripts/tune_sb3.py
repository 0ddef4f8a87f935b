"""Brief tuning / learning curves of the SB3 baselines on the qcp games.

    python scripts/tune_sb3.py --algo dqn --game qcp/CoopNav-3-v0 --steps 30000 --seed 0 \
        [--set learning_rate=1e-3 gamma=0.95 ...] [--json out.json]

Trains ``baselines.make_agent(algo, game, seed=seed, **overrides)`` for ``steps`` team steps (one
torch thread), then prints the learning curve (training ``normalized_reward`` averaged over
``--bins`` equal spans of steps, from ``agent.history``) and a greedy evaluation
(``predict_joint(deterministic=True)`` on fresh episodes of the team env): mean team reward per
step, success rate and mean episode length. A random policy is evaluated the same way with
``--algo random``.
"""

from __future__ import annotations

import argparse
import ast
import json
import time

import gymnasium as gym
import numpy as np
import torch

import qcp_envs  # noqa: F401


def evaluate(act, game: str, episodes: int, seed: int) -> dict:
    env = gym.make(game)
    rewards, successes, lengths = [], [], []
    for ep in range(episodes):
        obs, _ = env.reset(seed=10_000 + seed * 1000 + ep)
        done, n = False, 0
        while not done:
            obs, r, term, trunc, _ = env.step(act(obs, env))
            rewards.append(r)
            n += 1
            done = term or trunc
        successes.append(term)
        lengths.append(n)
    return {"eval_reward": float(np.mean(rewards)), "eval_success": float(np.mean(successes)),
            "eval_length": float(np.mean(lengths))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algo", default="dqn")
    parser.add_argument("--game", default="qcp/CoopNav-3-v0")
    parser.add_argument("--steps", type=int, default=30_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bins", type=int, default=6)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--set", nargs="*", default=[], help="overrides key=value (python literals)")
    parser.add_argument("--json", default=None, help="append the result as one JSON line to this file")
    args = parser.parse_args()
    torch.set_num_threads(1)
    overrides = {}
    for item in args.set:
        key, value = item.split("=", 1)
        try:
            overrides[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            overrides[key] = value
    start = time.perf_counter()
    result = {"algo": args.algo, "game": args.game, "steps": args.steps, "seed": args.seed, "overrides": overrides}
    if args.algo == "random":
        result.update(evaluate(lambda obs, env: env.action_space.sample(), args.game, args.episodes, args.seed))
    else:
        from baselines import make_agent

        agent = make_agent(args.algo, args.game, seed=args.seed, **overrides)
        agent.learn(args.steps)
        steps = np.array([h["timesteps"] for h in agent.history])
        reward = np.array([h["normalized_reward"] for h in agent.history])
        edges = np.linspace(0, steps[-1], args.bins + 1)
        curve = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = (steps > lo) & (steps <= hi)
            curve.append((int(hi), float(reward[sel].mean()) if sel.any() else float("nan")))
        result["curve"] = curve
        result["distinct_states"] = agent.history[-1]["distinct_states"]
        result.update(evaluate(lambda obs, env: agent.predict_joint(obs, deterministic=True), args.game,
                               args.episodes, args.seed))
    result["seconds"] = round(time.perf_counter() - start, 1)
    line = json.dumps(result)
    print(line)
    if args.json:
        with open(args.json, "a") as f:
            f.write(line + "\n")


if __name__ == "__main__":
    main()
