"""Issue 23's targets on finished runs of `python -m eval paper`: Q-CP's searched success against
vanilla-UCT's and its share of vanilla-UCT's expanded states, paired over the seeds both ran, with
the claims' 95 % paired bootstrap intervals and three-way verdicts (eval/claims.py).

    python -m eval paper --algos qcp vanilla-uct --out runs/eval23
    python scripts/search_targets.py runs/eval23 [more run folders]

Each target is one-sided, ``statistic <side> threshold``: MET when the whole interval lies on that
side, NOT MET when it lies wholly on the other, INCONCLUSIVE when it straddles the threshold.
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np
import pandas as pd

from eval.claims import (HELD, INCONCLUSIVE, NOT_HELD, Test, _difference, _Game, _num, _states_ratio, _success,
                         _worst_iteration_ratio)
from eval.report import per_run

WORDS = {HELD: "MET", NOT_HELD: "NOT MET", INCONCLUSIVE: "INCONCLUSIVE"}


def _never_succeeds(algo: str, name: str, side: str, threshold: float) -> Test:
    """The share of runs whose searches never succeed (plan success 0)."""
    return Test(name, lambda g, s: {"p": (g.run_value(algo, "plan_success_rate", s) == 0).astype(float)},
                lambda m: m["p"], side, threshold)


def targets(env: str) -> list[Test]:
    """Issue 23's "done when" for the game ``env``: success within 0.05 of vanilla-UCT's and the
    states bound the paper states for that game (and, on the door, the success floor and the
    share of runs that never pass)."""
    tests = [_difference("qcp", "vanilla-uct", "plan_success_rate", "Q-CP - vanilla-UCT success by plan", ">=",
                         -0.05)]
    if env == "qcp/CoopNav-3-v0":
        tests += [_worst_iteration_ratio("qcp", "vanilla-uct", "largest Q-CP / vanilla-UCT states, iterations 2..",
                                         "<=", 0.55),
                  _states_ratio("qcp", "vanilla-uct", "Q-CP / vanilla-UCT states, iterations 2.. together", "<=", 0.55)]
    elif env == "qcp/YoubotHandover-v0":
        tests += [_worst_iteration_ratio("qcp", "vanilla-uct", "largest Q-CP / vanilla-UCT states, iterations 2..",
                                         "<=", 0.45)]
    elif env == "qcp/DoorPassing-v1":
        tests += [_success("qcp", "Q-CP success by plan", ">=", 0.8),
                  _states_ratio("qcp", "vanilla-uct", "Q-CP / vanilla-UCT states, last iterations", "<=", 0.45,
                                last=True),
                  _never_succeeds("qcp", "share of Q-CP runs that never pass", "<=", 0.1)]
    return tests


def evaluate(folder: pathlib.Path) -> list[dict]:
    folder = pathlib.Path(folder)
    config = json.loads((folder / "experiment.json").read_text())["config"]
    final = int(config.get("final_iterations", 5))
    frame = pd.read_csv(folder / "metrics.csv")
    runs = per_run(frame, final)
    out = []
    for game in dict.fromkeys(frame["game"]):
        g = _Game(frame[frame["game"] == game], runs[runs["game"] == game], final)
        if not g.has("qcp", "vanilla-uct"):
            continue
        seeds = g.seeds("qcp", "vanilla-uct")
        env = frame.loc[frame["game"] == game, "env"].iloc[0]
        success = {a: g.run_value(a, "plan_success_rate", seeds) for a in ("qcp", "vanilla-uct")}
        out.append({"game": game, "env": env, "seeds": [int(s) for s in seeds],
                    "success_by_seed": {a: np.round(v, 3).tolist() for a, v in success.items()},
                    "tests": [t.run(g, seeds) for t in targets(env)]})
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folders", nargs="+", type=pathlib.Path, help="run folders of `python -m eval paper`")
    parser.add_argument("--json", type=pathlib.Path, help="also write the verdicts to this JSON file")
    args = parser.parse_args(argv)
    results = [r for folder in args.folders for r in evaluate(folder)]
    print("| game | target | estimate | 95 % interval | seeds | verdict |")
    print("| --- | --- | ---: | --- | ---: | --- |")
    for r in results:
        for t in r["tests"]:
            lo, hi = t["ci95"]
            print(f"| {r['game']} | {t['statistic']} {t['side']} {t['threshold']:g} | {_num(t['estimate'])} | "
                  f"[{_num(lo)}, {_num(hi)}] | {t['seeds']} | {WORDS.get(t['verdict'], t['verdict'])} |")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=float))


if __name__ == "__main__":
    main()
