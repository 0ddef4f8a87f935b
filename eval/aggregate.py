"""Across games: normalised scores and rliable's aggregates with stratified bootstrap intervals.

Per game, an algorithm's run scores ``(episode reward - floor) / (ceiling - floor)``: the floor is
random-UCT's mean episode reward on that game (a search with no selection), the ceiling the game's
reference row (the exact optimum, or the hand-over's stated reference search), so 0 = random-UCT
and 1 = the reference. Over the games' runs (a ``runs x games`` matrix per algorithm, the seed the
run), the aggregates of Agarwal et al. (NeurIPS 2021, the rliable library): the interquartile mean,
the mean, the optimality gap (how far below 1 the scores fall, capped at 1), the probability that
Q-CP's run beats another algorithm's on a game (Mann-Whitney, averaged over games), and
performance profiles (the fraction of runs scoring above tau). Intervals: 95 % percentile intervals
of a stratified bootstrap (runs resampled within each game, 10,000 resamples, fixed seed), as
rliable's ``StratifiedBootstrap``.

The definitions are rliable's (``rliable.metrics``; tests/test_aggregate.py checks them against it);
the bootstrap is ours because rliable's needs ``arch``, which does not import with pandas 3.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

import numpy as np
import pandas as pd

FLOOR = "random-uct"
REPS = 10_000
SEED = 0
TAUS = np.linspace(0.0, 1.2, 25)  # performance profiles' thresholds


# ------------------------------------------------------------------ rliable's definitions, batched
def iqm(scores: np.ndarray) -> np.ndarray:
    """The 25 % trimmed mean of all runs and tasks; ``scores`` ``(..., runs, tasks)``."""
    flat = np.sort(scores.reshape(*scores.shape[:-2], -1), axis=-1)
    n = flat.shape[-1]
    cut = int(0.25 * n)  # scipy.stats.trim_mean's count
    return flat[..., cut:n - cut].mean(axis=-1)


def mean(scores: np.ndarray) -> np.ndarray:
    """The mean over tasks of each task's mean over runs."""
    return scores.mean(axis=-2).mean(axis=-1)


def optimality_gap(scores: np.ndarray, gamma: float = 1.0) -> np.ndarray:
    """``gamma`` minus the mean of the scores capped at ``gamma``."""
    return gamma - np.minimum(scores, gamma).reshape(*scores.shape[:-2], -1).mean(axis=-1)


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X's run > Y's run) on a task, ties counting a half (Mann-Whitney U / (n m); equal score
    vectors give 0.5, as rliable sets them), averaged over tasks. ``x``, ``y``: ``(..., runs, tasks)``."""
    greater = (x[..., :, None, :] > y[..., None, :, :]).mean(axis=(-3, -2))
    ties = (x[..., :, None, :] == y[..., None, :, :]).mean(axis=(-3, -2))
    return (greater + 0.5 * ties).mean(axis=-1)


def score_distribution(scores: np.ndarray, taus: np.ndarray = TAUS) -> np.ndarray:
    """The fraction of runs (over all tasks) scoring above each tau: ``(..., len(taus))``."""
    flat = scores.reshape(*scores.shape[:-2], -1)
    return (flat[..., None, :] > np.asarray(taus)[:, None]).mean(axis=-1)


# ------------------------------------------------------------------ the stratified bootstrap
def stratified_resamples(n_runs: int, n_tasks: int, reps: int = REPS, seed: int = SEED) -> np.ndarray:
    """Run indices ``(reps, runs, tasks)``: each resample draws each task's runs with replacement."""
    return np.random.default_rng(seed).integers(0, n_runs, size=(reps, n_runs, n_tasks))


def _take(scores: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return np.take_along_axis(scores[None], idx, axis=1)


def interval(statistic: Callable[..., np.ndarray], *scores: np.ndarray, reps: int = REPS,
             seed: int = SEED) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The statistic of ``scores`` (each ``(runs, tasks)``) and its 95 % stratified bootstrap
    percentile interval: ``(estimate, lo, hi)``. Each argument is resampled on its own draws."""
    estimate = statistic(*scores)
    draws = [_take(s, stratified_resamples(*s.shape, reps, seed + i)) for i, s in enumerate(scores)]
    values = statistic(*draws)
    lo, hi = np.percentile(values, [2.5, 97.5], axis=0)
    return estimate, lo, hi


# ------------------------------------------------------------------ the record's scores
def normalised_scores(per_seed: pd.DataFrame, algorithms: Sequence[str], reference_algos: Sequence[str] = ("optimal", "reference"),
                      floor: str = FLOOR) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Each algorithm's ``(runs, games)`` matrix of normalised episode rewards (runs in seed order),
    from a per_seed table (eval.report.per_seed_table), and the floors and ceilings per game. An
    algorithm without the same number of seeds on every game is left out."""
    games = list(dict.fromkeys(per_seed["game"]))
    bounds: dict[str, Any] = {"floor_algo": floor, "games": games, "floor": {}, "ceiling": {}, "ceiling_algo": {}}
    for game in games:
        g = per_seed[per_seed["game"] == game]
        ref = g[g["algo"].isin(reference_algos)]
        low = g.loc[g["algo"] == floor, "episode_reward"]
        if ref.empty or low.empty:
            return {}, bounds
        bounds["floor"][game] = float(low.mean())
        bounds["ceiling"][game] = float(ref["episode_reward"].mean())
        bounds["ceiling_algo"][game] = str(ref["algo"].iloc[0])
    out = {}
    for algo in algorithms:
        columns = []
        for game in games:
            rows = per_seed[(per_seed["game"] == game) & (per_seed["algo"] == algo)].sort_values("seed")
            span = bounds["ceiling"][game] - bounds["floor"][game]
            columns.append(((rows["episode_reward"] - bounds["floor"][game]) / span).to_numpy(float))
        if columns and all(len(c) == len(columns[0]) > 0 for c in columns) and all(np.isfinite(c).all() for c in columns):
            out[algo] = np.stack(columns, axis=1)
    return out, bounds


def aggregates(per_seed: pd.DataFrame, algorithms: Sequence[str], versus: str = "qcp", reps: int = REPS) -> dict[str, Any]:
    """Everything :func:`aggregates_markdown` shows, as plain numbers: per game the mean normalised
    score of each algorithm, the aggregates with intervals, ``versus``'s probability of improvement
    over each other algorithm, and the performance profiles."""
    scores, bounds = normalised_scores(per_seed, algorithms)
    result: dict[str, Any] = {**bounds, "reps": reps, "seed": SEED, "versus": versus, "per_game": {}, "aggregates": {},
                              "improvement": {}, "profiles": {"tau": TAUS.round(3).tolist()}}
    for algo, s in scores.items():
        result["per_game"][algo] = dict(zip(bounds["games"], s.mean(axis=0).round(4).tolist()))
        result["aggregates"][algo] = {name: [round(float(v), 4) for v in interval(f, s, reps=reps)]
                                      for name, f in (("iqm", iqm), ("mean", mean), ("optimality_gap", optimality_gap))}
        result["profiles"][algo] = score_distribution(s).round(4).tolist()
    if versus in scores:
        for algo, s in scores.items():
            if algo != versus and s.shape == scores[versus].shape:
                result["improvement"][algo] = [round(float(v), 4) for v in
                                               interval(probability_of_improvement, scores[versus], s, reps=reps)]
    return result


def score_text(x: float) -> str:
    """A normalised score or aggregate as results.md shows it: two decimals, never "-0.00"."""
    return f"{round(x, 2) + 0.0:.2f}"


def score_interval_text(v: Sequence[float]) -> str:
    """An (estimate, low, high) triple as results.md shows it: ``0.80 [0.78, 0.83]``."""
    return f"{score_text(v[0])} [{score_text(v[1])}, {score_text(v[2])}]"


def aggregates_markdown(result: Mapping[str, Any], labels: Mapping[str, str]) -> str:
    """The section of results.md: normalised scores per game, the aggregates, Q-CP's probability
    of improvement."""
    if not result.get("aggregates"):
        return ""
    games = result["games"]
    num, cell = score_text, score_interval_text
    lines = ["## Across games", "",
             f"Normalised score per run = (episode reward - {result['floor_algo']}'s mean) / (reference - "
             f"{result['floor_algo']}'s mean), per game (0 = {result['floor_algo']}, 1 = the reference row: "
             + ", ".join(f"{labels.get(g, g)} {result['ceiling_algo'][g]}" for g in games)
             + "). Aggregates over all games' runs as rliable defines them; 95 % stratified bootstrap intervals "
             f"({result['reps']:,} resamples of the runs within each game, seed {result['seed']}; eval/aggregate.py).", "",
             "| algorithm | " + " | ".join(labels.get(g, g) for g in games) + " | IQM | mean | optimality gap |",
             "|---|" + "---|" * (len(games) + 3)]
    for algo, agg in result["aggregates"].items():
        per_game = result["per_game"][algo]
        lines.append(f"| {algo} | " + " | ".join(num(per_game[g]) for g in games) + " | "
                     + " | ".join(cell(agg[k]) for k in ("iqm", "mean", "optimality_gap")) + " |")
    if result.get("improvement"):
        versus = result["versus"]
        lines += ["", f"Probability that a {versus} run scores above the other algorithm's run on the same game "
                  "(Mann-Whitney, averaged over games; 0.5 = neither):", "",
                  "| algorithm | P(" + versus + " > algorithm) |", "|---|---|"]
        lines += [f"| {algo} | {cell(v)} |" for algo, v in result["improvement"].items()]
    return "\n".join(lines) + "\n"


__all__ = ["FLOOR", "REPS", "TAUS", "iqm", "mean", "optimality_gap", "probability_of_improvement", "score_distribution",
           "stratified_resamples", "interval", "normalised_scores", "aggregates", "aggregates_markdown",
           "score_text", "score_interval_text"]
