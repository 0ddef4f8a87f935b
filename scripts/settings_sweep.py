"""One algorithm on one game of the paper's experiment with some settings changed, on the
experiment's paired **tuning** seeds: success by plan, states expanded per iteration, final reward.

    python scripts/settings_sweep.py door qcp --set learning.samples=tree          # every tuning seed (0-19)
    python scripts/settings_sweep.py door qcp --seeds 0-7 --set learning.samples=tree
    python scripts/settings_sweep.py coopnav qcp --seeds 0-7 --iterations 12 --plan-episodes 0 \
        --set admission.lambda_schedule=quadratic --against vanilla-uct
    python scripts/settings_sweep.py door td-search --seeds 0-9 --env start_rows=2 --set policy_steps=10

Each run is `eval.runs.run_one` of the spec `python -m eval paper` would make (same run seed,
same evaluation episodes), with the `--set` hyperparameters merged over the experiment file's.
`--against ALGO` runs ALGO with the same changes (and seeds) and prints the per-iteration ratio of
expanded states, mean over seeds of the per-seed ratios. `--env KEY=VALUE` plays a variant of the
game: its scenario built with those keywords (e.g. the door's `start_rows`, `rows`, `side_columns`),
registered under a new gymnasium id that the (forked) workers inherit. Prints one JSON line per
algorithm.

Settings are chosen on tuning seeds only: a seed of the experiment's evaluation set is refused
(docs/benchmark.md, "Seeds: tuning and evaluation").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from multiprocessing import Pool

import numpy as np

from eval.configs import ConfigError, apply_sets, deep_merge, describe_seeds, load_experiment, parse_seeds, seed_sets
from eval.runs import check_runs, plan_runs, run_one


def tuning_seeds(text: str | None, config: str = "paper") -> list[int]:
    """The seeds to sweep: ``text`` (``"0-7"``, ``"0,3"``) or every tuning seed of the experiment
    ``config``; never an evaluation seed."""
    sets = seed_sets(load_experiment(config))
    seeds = parse_seeds(text, "--seeds") if text else sets["tuning"]
    held_out = sorted(set(seeds) & set(sets["evaluation"]))
    if held_out:
        raise ConfigError(f"--seeds {text}: {held_out} are evaluation seeds, kept for the run of record; sweep the "
                          f"tuning seeds {describe_seeds(sets['tuning'])}")
    return seeds


def variant_env(env_id: str, env_kwargs: dict) -> str:
    """``env_id`` with its scenario keywords changed, registered under a new id (``...Variant-v0``)."""
    import gymnasium as gym

    import qcp_envs  # noqa: F401  (registers the games)

    base = gym.spec(env_id)
    variant = f"{base.namespace}/{base.name}Variant-v{base.version}"
    gym.registry.pop(variant, None)  # a later call with other keywords must not play the earlier variant
    gym.register(variant, entry_point=base.entry_point, max_episode_steps=base.max_episode_steps,
                 kwargs={**base.kwargs, **env_kwargs})
    gym.make(variant).close()  # a misspelt keyword fails here, before any run
    return variant


def sweep_specs(game: str, algo: str, seeds: list[int], settings: dict, iterations: int | None, plan_episodes: int,
                eval_episodes: int, env_kwargs: dict | None = None, config_name: str = "paper") -> list:
    """The runs of one algorithm: the experiment's specs with the changes merged in."""
    config = load_experiment(config_name)
    specs = plan_runs(config, algorithms=[algo], games=[game], seeds=seeds)
    env = variant_env(specs[0].env, env_kwargs) if env_kwargs else specs[0].env
    return [dataclasses.replace(s, env=env, hyperparameters=deep_merge(s.hyperparameters, settings),  # nested keys kept
                                plan_episodes=plan_episodes, eval_episodes=eval_episodes,
                                iterations=iterations or s.iterations)
            for s in sorted(specs, key=lambda s: s.seed)]


def sweep(specs: list, settings: dict, workers: int, env_kwargs: dict | None = None,
          config_name: str = "paper") -> dict:
    config = load_experiment(config_name)
    start = time.perf_counter()
    with Pool(workers) as pool:
        results = pool.map(run_one, specs)
    last = [r["records"][-1] for r in results]
    expanded = np.array([[rec["new_expanded_states"] for rec in r["records"]] for r in results], dtype=float)
    reward = np.array([[rec["normalized_reward"] for rec in r["records"]] for r in results])
    final = int(config.get("final_iterations", 5))
    return {"game": specs[0].game, "algo": specs[0].algo, "settings": settings, "env_kwargs": env_kwargs or {},
            "seeds": [s.seed for s in specs],
            "plan_success": float(np.mean([x.get("plan_success_rate", np.nan) for x in last])),
            "plan_success_by_seed": [x.get("plan_success_rate") for x in last],
            "greedy_success": float(np.mean([x.get("eval_success_rate", np.nan) for x in last])),
            "final_reward": float(reward[:, -final:].mean()),
            "expanded_last": float(expanded[:, -final:].sum(axis=1).mean()),
            "expanded_by_seed": expanded.astype(int).tolist(),
            "seconds": round(time.perf_counter() - start), "_expanded": expanded}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("game")
    parser.add_argument("--config", default="paper", help="the experiment file whose game, settings and tuning seeds "
                        "are swept (default: paper; e.g. scaling)")
    parser.add_argument("algo")
    parser.add_argument("--seeds", default=None, help="tuning seeds to sweep, e.g. 0-7 (default: all of them)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                        help="a scenario keyword of the game's variant (repeatable)")
    parser.add_argument("--iterations", type=int)
    parser.add_argument("--plan-episodes", type=int, default=10)
    parser.add_argument("--eval-episodes", type=int, default=0)
    parser.add_argument("--against", metavar="ALGO")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    settings = apply_sets({}, args.set)
    env_kwargs = apply_sets({}, args.env)
    try:
        seeds = tuning_seeds(args.seeds, args.config)
    except ConfigError as exc:
        parser.error(str(exc))
    runs = [sweep_specs(args.game, algo, seeds, settings, args.iterations, args.plan_episodes, args.eval_episodes,
                        env_kwargs, args.config) for algo in [args.algo] + ([args.against] if args.against else [])]
    try:  # every algorithm's settings are checked before the first run (the agents check their arguments)
        for specs in runs:
            check_runs(specs)
    except ConfigError as exc:
        parser.error(f"{exc} (--set applies to --against {args.against} too)" if args.against else str(exc))
    rows = [sweep(specs, settings, args.workers, env_kwargs, args.config) for specs in runs]
    if args.against:
        ratio = (rows[0]["_expanded"] / rows[1]["_expanded"]).mean(axis=0)
        rows[0]["ratio_by_iteration"] = ratio.round(3).tolist()
        rows[0]["ratio_last"] = rows[0]["expanded_last"] / rows[1]["expanded_last"]
    for row in rows:
        row.pop("_expanded")
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
