"""The built-in games' compiled search against another checkout's, in one run on one machine.

    python -m benchmarks.search_against OTHER_CHECKOUT [--quick] [--rounds N]

Times the compiled team search (simulations/s, each state searched with empty Q-hat caches, by
that checkout's own ``benchmarks.search_bench.time_ours``, after 5 iterations as its ``trained``) of
Q-CP, the paper's GMR Q-CP (``qcp-paper``) and vanilla-UCT on CoopNav-3, Q-CP on DoorPassing and
vanilla-UCT and Q-CP (data-support test, radius 0.3) on the hand-over, in this checkout and in
``OTHER_CHECKOUT`` (e.g. a
``git worktree`` of an older commit), each in a subprocess of its own with the other's files off
the path, alternating ``--rounds`` times (default 2) so that both see the same load; prints each
round's figures and the ratio of the medians (this checkout / the other). The numba cache is
warm after the first round of each checkout (the first is a warm-up: compile time is not measured
here, see docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys

HERE = pathlib.Path(__file__).resolve().parent.parent

#: (label, algorithm, game, make_agent overrides)
CASES = [
    ("qcp, coopnav", "qcp", "qcp/CoopNav-3-v0", {}),
    ("qcp-paper, coopnav", "qcp-paper", "qcp/CoopNav-3-v0", {}),
    ("vanilla-uct, coopnav", "vanilla-uct", "qcp/CoopNav-3-v0", {}),
    ("qcp, door", "qcp", "qcp/DoorPassing-v1", {}),
    ("vanilla-uct, handover", "vanilla-uct", "qcp/YoubotHandover-v0", {"learning": {"samples": "tree"}}),
    ("qcp support_radius 0.3, handover", "qcp", "qcp/YoubotHandover-v0",
     {"learning": {"samples": "tree"}, "policy_kwargs": {"support_radius": 0.3}}),
]

_CHILD = r"""
import json, sys
import gymnasium as gym
import numpy as np
from baselines import make_agent
from benchmarks.search_bench import time_ours
cases, quick = json.loads(sys.argv[1]), sys.argv[2] == "1"
out = {}
for label, algo, game, overrides in cases:
    try:
        gym.spec(game)
    except gym.error.Error:  # a checkout from before the door's id counted its releases (issue 41): the same game as -v0
        game = game.replace("-v1", "-v0")
    # search_bench's trained(): one refit per iteration, 5 team steps an iteration
    learning = {"refit": "iteration", **overrides.pop("learning", {})}
    agent = make_agent(algo, gym.make(game), seed=0, policy_steps=5, n_simulations=8 if quick else 32,
                       learning=learning, **overrides)
    agent.learn(agent.policy_steps * (2 if quick else 5))
    states = agent.game.sample_initial_states(np.random.default_rng(1), 6 if quick else 30)
    time_ours(agent._search, agent.policy, states[:2], agent.iteration + 1)  # loads the compiled kernel
    out[label] = time_ours(agent._search, agent.policy, states, agent.iteration + 1)["simulations_per_s"]
print("RESULT " + json.dumps(out))
"""


def _measure(checkout: pathlib.Path, quick: bool) -> dict:
    env = {**os.environ, "PYTHONPATH": str(checkout)}
    done = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(CASES), "1" if quick else "0"], cwd=str(checkout),
                          env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        raise SystemExit(f"the search in {checkout} failed:\n{done.stderr[-3000:]}")
    line = next(line for line in done.stdout.splitlines() if line.startswith("RESULT "))
    return json.loads(line[len("RESULT "):])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("other", type=pathlib.Path, help="the other checkout (a folder with qcp_agents/)")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args(argv)
    other = args.other.resolve()
    if not (other / "qcp_agents").is_dir():
        parser.error(f"{other} is not a checkout of this project (no qcp_agents/)")
    runs: dict[str, list[dict]] = {"this": [], "other": []}
    for r in range(args.rounds):
        for name, checkout in (("other", other), ("this", HERE)):
            runs[name].append(_measure(checkout, args.quick))
            print(f"round {r + 1}, {name}: " + ", ".join(f"{k} {v:.0f}/s" for k, v in runs[name][-1].items()),
                  flush=True)
    print("\n| search (compiled, team) | this checkout, simulations/s | other, simulations/s | ratio |")
    print("|---|---|---|---|")
    for label, *_ in CASES:
        mine = statistics.median(run[label] for run in runs["this"])
        theirs = statistics.median(run[label] for run in runs["other"])
        print(f"| {label} | {mine:.0f} | {theirs:.0f} | {mine / theirs:.2f} |")


if __name__ == "__main__":
    main()
