"""Re-run some runs of the committed run of record (docs/results/) with today's code and compare
their per-seed numbers with the record's: the check that a redesign kept the results.

    python scripts/reproduce_record.py --games coopnav --algos qcp vanilla-uct --seeds 1
    python scripts/reproduce_record.py --games coopnav door handover --algos qcp --seeds 1 --out runs/repro

The record's experiment (docs/results/experiment.json, in the keywords of the release that ran it)
is upgraded to today's keywords with the behaviour it had (`qcp_agents.migration.upgrade_keywords`,
with that release's class defaults pinned), written to OUT/record_config.yaml, and run with
`python -m eval paper --config OUT/record_config.yaml` on the first N evaluation seeds. Then each
(game, algorithm, seed) row of OUT/per_seed.csv is compared with the record's, column by column
(timing columns aside); the script exits 1 when a row differs. The numbers are the same on one
CPU type: another machine's BLAS may round the learned values differently.
"""

from __future__ import annotations

import argparse
import copy
import json
import pathlib
import subprocess
import sys

import pandas as pd

ROOT = pathlib.Path(__file__).resolve().parents[1]
RECORD = ROOT / "docs" / "results"
#: the per-seed numbers the report derives from a run (docs/results/per_seed.csv)
COLUMNS = ["final_reward", "episode_reward", "success", "plan_success_rate", "eval_success_rate", "expanded_states",
           "states_ratio"]


def upgraded_config(config: dict) -> dict:
    """The record's experiment with every planner layer in today's keywords, that release's class
    defaults pinned under them; the learners' layers are left as they are (their ``n_steps`` and
    ``learning_rate`` are SB3's)."""
    from qcp_agents.migration import upgrade_keywords

    config = copy.deepcopy(config)
    learners = {algo for algo, kind in (config.get("kinds") or {}).items() if kind != "planner"} | {"learner"}
    if any("all" in layers for layers in [config.get("defaults") or {}, *config["games"].values()]):
        raise SystemExit("the record has an 'all' layer, shared by planners and learners: upgrade it by hand")
    defaults = config.setdefault("defaults", {})
    defaults["planner"] = upgrade_keywords(defaults.get("planner") or {}, pin_earlier_defaults=True)
    for layers in (defaults, *config["games"].values()):
        for key, value in layers.items():
            if isinstance(value, dict) and key not in learners and not (layers is defaults and key == "planner"):
                if key == "reference":  # its algo and seeds, then a planner's keywords
                    rest = {k: v for k, v in value.items() if k not in ("algo", "seeds")}
                    layers[key] = {**{k: v for k, v in value.items() if k in ("algo", "seeds")},
                                   **upgrade_keywords(rest)}
                else:
                    layers[key] = upgrade_keywords(value)
    return config


def compare(out: pathlib.Path) -> int:
    """Print the record's and today's numbers of every row run; the number of rows that differ."""
    record = pd.read_csv(RECORD / "per_seed.csv").set_index(["game", "algo", "seed"])
    now = pd.read_csv(out / "per_seed.csv").set_index(["game", "algo", "seed"])
    now = now[now.index.isin(record.index)]
    differing = 0
    for key, row in now.iterrows():
        old = record.loc[key]
        # a states ratio is to vanilla-UCT's run on the same seed: none when that run was not redone
        peerless = (key[0], "vanilla-uct", key[2]) not in now.index
        diffs = {c: (old[c], row[c]) for c in COLUMNS if c in now and not (pd.isna(old[c]) and pd.isna(row[c]))
                 and not (c == "states_ratio" and peerless and pd.isna(row[c])) and old[c] != row[c]}
        differing += bool(diffs)
        print(f"{'/'.join(map(str, key)):32s} " + ("identical" if not diffs else
              "DIFFERS " + ", ".join(f"{c}: record {a} now {b}" for c, (a, b) in diffs.items())))
    print(f"{len(now)} runs compared with the run of record, {differing} differ")
    return differing


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--games", nargs="+", default=["coopnav"])
    parser.add_argument("--algos", nargs="+", default=["qcp", "vanilla-uct"])
    parser.add_argument("--seeds", type=int, default=1, help="the first N evaluation seeds (default 1)")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/reproduce_record"))
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    experiment = json.loads((RECORD / "experiment.json").read_text())
    args.out.mkdir(parents=True, exist_ok=True)
    config_path = args.out / "record_config.yaml"
    config_path.write_text(json.dumps(upgraded_config(experiment["config"]), indent=1))  # JSON is YAML
    command = [sys.executable, "-m", "eval", "paper", "--config", str(config_path), "--out", str(args.out),
               "--games", *args.games, "--algos", *args.algos, "--seeds", str(args.seeds),
               "--workers", str(args.workers), "--no-tensorboard", "--no-progress"]
    print(" ".join(command[1:]), flush=True)
    subprocess.run(command, check=True, cwd=ROOT)
    return 1 if compare(args.out) else 0


if __name__ == "__main__":
    sys.exit(main())
