"""The record as marl-eval JSON, the format BenchMARL and Mava exchange results in
(github.com/instadeepai/marl-eval, "Usage"): ``environment -> task -> algorithm -> run -> step``.

One environment per game (its label, e.g. ``CoopNav-3``), whose one task is its Gymnasium id; a run
is a seed (``seed_100``); ``step_<k>`` is the run's k-th iteration (a planner's iteration, a
learner's logging window: the same number per game) with ``step_count`` = the simulator
transitions so far and the iteration's normalised reward; ``absolute_metrics`` holds the run's
final normalised reward (the mean over its last iterations, results.csv's "final normalized
reward"). marl-eval asks every step and the absolute metrics for the same metric names, so the
episode reward and the normalised score of eval/aggregate.py, which have no per-step values, stay
in per_seed.csv and results.md. Metric values are lists, as marl-eval reads them (one value here:
the run's). Reference rows are not algorithms and are left out.
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import pandas as pd


FILE = "marl_eval.json"


def _value(x: Any) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def marl_eval_record(seeds: pd.DataFrame, algorithms: Sequence[str], labels: Mapping[str, str],
                     env_ids: Mapping[str, str], frame: pd.DataFrame | None = None) -> dict[str, Any]:
    """The record as marl-eval's nested dict, from the per-seed table (eval.report.per_seed_table)
    and, when the run's per-iteration metrics ``frame`` is given, each run's steps."""
    record: dict[str, Any] = {}
    for game in dict.fromkeys(seeds["game"]):
        steps_of_game = None
        if frame is not None:
            planners = frame[(frame["game"] == game) & frame["expanded_states"].notna()]
            steps_of_game = int(planners["iteration"].max()) if len(planners) else None
        task: dict[str, Any] = {}
        for algo in algorithms:
            rows = seeds[(seeds["game"] == game) & (seeds["algo"] == algo)].sort_values("seed")
            if rows.empty:
                continue
            runs = {}
            for row in rows.itertuples(index=False):
                run: dict[str, Any] = {}
                if steps_of_game is not None:
                    curve = frame[(frame["game"] == game) & (frame["algo"] == algo) & (frame["seed"] == row.seed)]
                    curve = curve.sort_values("iteration").head(steps_of_game)
                    for k, it in enumerate(curve.itertuples(index=False)):
                        run[f"step_{k}"] = {"step_count": int(it.simulator_transitions),
                                            "normalized_reward": [_value(it.normalized_reward)]}
                run["absolute_metrics"] = {"normalized_reward": [_value(row.final_reward)]}
                runs[f"seed_{int(row.seed)}"] = run
            task[algo] = runs
        record[labels.get(game, game)] = {env_ids.get(game, game): task}
    return record


__all__ = ["FILE", "marl_eval_record"]
