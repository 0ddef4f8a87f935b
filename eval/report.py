"""From the combined metrics to the paper's figures, a results table and a timing summary.

Per game (PNG, matplotlib Agg):

* ``<game>_reward.png``: normalized reward per iteration, mean over seeds (dotted line) with a
  +-1 std band (clipped to [0, 1]), one colour per algorithm (Figs. 2a-4a); ``smooth=k`` averages
  each seed's curve over its last k iterations first;
* ``<game>_states.png``: the planners' expanded states (the paper's "explored states") after each
  iteration (mean over seeds), one bar per planner per iteration: those of the earlier iterations
  in the planner's colour, those of the iteration as a light top of the same colour (Figs. 2b-4b);
* ``<game>_reward_vs_expanded.png``: the planners' normalized reward against expanded states (the
  paper's trade-off; a learner expands nothing, so it has no point here);
* ``<game>_reward_vs_transitions.png`` and ``<game>_reward_vs_cpu.png``: every algorithm's
  normalized reward against the simulator transitions it caused and against the CPU seconds it
  spent learning, the two axes on which planners and learners measure the same thing
  (docs/metrics.md);
* ``<game>_per_seed.png``: every seed's success rate and expanded-states ratio to vanilla-UCT as
  dots, so a bimodal result (runs that always pass and runs that never do) reads as one.

``results.md`` / ``results.csv``: per game and algorithm, over seeds, the mean, the interquartile
mean (IQM) and a 95% percentile bootstrap interval over seeds (fixed seed; docs/benchmark.md,
"Intervals") of the final normalized reward (mean over the last ``final_iterations`` iterations of
each run), expanded states (planners), distinct states, simulator transitions, CPU seconds, wall
time and the success rates (the seed is the unit: the episodes of one seed share its Q-hat, so they
are not independent), and how many runs never succeeded. ``per_seed.csv``: one row per run with its
success and expanded-states ratio. Every metric is defined once, in :mod:`qcp_envs.metrics`.
"""

from __future__ import annotations

import io
import json
import math
import pathlib
from statistics import NormalDist
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from eval.aggregate import aggregates, aggregates_markdown, score_interval_text, score_text
from eval.export import FILE as MARL_EVAL_FILE, marl_eval_record
from eval.files import atomic_write_bytes, atomic_write_text
from eval.stats import CONFIDENCE, Estimate, bootstrap_interval, finite_values, iqm

#: table metrics: column -> (label, how a run's value is taken from its rows)
METRICS = {
    "final_reward": "final normalized reward",
    "episode_reward": "episode reward",
    "expanded_states": "expanded states (planners)",
    "distinct_states": "distinct states",
    "simulator_transitions": "simulator transitions",
    "cpu_seconds": "CPU s learning",
    "wall_time": "wall time (s)",
}
PALETTE = {"qcp": "tab:red", "td-search": "tab:green", "vanilla-uct": "tab:blue", "random-uct": "tab:orange",
           "qcp-q0": "tab:pink", "qcp-paper": "tab:cyan", "dqn": "tab:purple", "ppo": "tab:brown",
           "ppo-shared": "tab:olive"}


def _colour(algo: str, i: int) -> str:
    return PALETTE.get(algo, f"C{i % 10}")


def wilson_interval(successes: float, trials: float, confidence: float = CONFIDENCE) -> Estimate:
    """A rate ``successes / trials`` and its Wilson score interval (inside [0, 1], sensible at 0 and
    at 1 and for few trials, unlike the normal approximation); NaN for no trials."""
    n = float(trials)
    if n <= 0:
        return Estimate(math.nan, math.nan, math.nan, 0)
    p = float(successes) / n
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    denominator = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denominator
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denominator
    lo = 0.0 if successes <= 0 else max(0.0, centre - half)
    hi = 1.0 if successes >= n else min(1.0, centre + half)
    return Estimate(p, lo, hi, int(round(n)))


def success_interval(rates: Sequence[float], episodes: Sequence[float] | None) -> Estimate:
    """A success rate over seeds: the mean of the per-seed rates with a percentile bootstrap over
    seeds (a seed's episodes share its learned values, so the seed is the unit: a bimodal
    algorithm, whose runs pass always or never, gets the wide interval it deserves). One seed: the
    Wilson interval over its ``episodes`` (when counted), the only spread there is."""
    r = finite_values(rates)
    if len(r) != 1 or episodes is None:
        return bootstrap_interval(r)
    e = np.asarray(episodes, dtype=float)
    e = e[np.isfinite(np.asarray(rates, dtype=float))]
    if not np.isfinite(e).all():
        return bootstrap_interval(r)
    return wilson_interval(float(np.round(r * e).sum()), float(e.sum()))


def episode_reward(row: Mapping[str, Any]) -> float:
    """A run's mean per-step reward over its full evaluation episodes: those its searches acted
    (``plan_reward``) for a planner, else those of its greedy policy (``eval_reward``)."""
    for col in ("plan_reward", "eval_reward"):
        value = row.get(col, math.nan)
        if value is not None and np.isfinite(value):
            return float(value)
    return math.nan


def per_run(frame: pd.DataFrame, final_iterations: int) -> pd.DataFrame:
    """One row per run: final reward (mean of the last ``final_iterations`` iterations), totals."""
    rows = []
    for (game, algo, seed), g in frame.groupby(["game", "algo", "seed"], sort=False):
        g = g.sort_values("iteration")
        k = max(1, min(final_iterations, len(g)))
        last = g.iloc[-1]
        row = {"game": game, "algo": algo, "seed": seed,
               "final_reward": float(g["normalized_reward"].iloc[-k:].mean()),
               "expanded_states": float(last.get("expanded_states", math.nan)),  # NaN: a learner's
               "distinct_states": float(last["distinct_states"]),
               "simulator_transitions": float(last["simulator_transitions"]),
               "cpu_seconds": float(last["cpu_seconds"]),
               "timesteps": float(last.get("timesteps_budget", math.nan)),  # team steps trained
               "wall_time": float(last.get("run_time", g["iteration_time"].sum())),
               "iterations": len(g)}
        for col in ("eval_success_rate", "eval_episodes", "eval_reward", "plan_success_rate", "plan_episodes",
                    "plan_reward", "cpu_time"):
            if col in g:
                row[col] = float(last[col])
        row["episode_reward"] = episode_reward(row)
        row["success"], row["success_by"] = run_success(row)
        rows.append(row)
    return pd.DataFrame(rows)


def run_success(row: Mapping[str, Any]) -> tuple[float, str]:
    """A run's success rate and how it was acted: by its searches (``plan``) for a planner, else
    by its greedy policy (``predict``); NaN when neither was played."""
    for col, how in (("plan_success_rate", "plan"), ("eval_success_rate", "predict")):
        value = row.get(col, math.nan)
        if value is not None and np.isfinite(value):
            return float(value), how
    return math.nan, ""


#: the algorithm every planner's states are compared with, seed by seed
STATES_BASELINE = "vanilla-uct"


def searched_states(frame: pd.DataFrame) -> pd.Series | None:
    """The states a planner's searches expanded in each iteration (the paper's count), NaN on a
    learner's rows; None when no planner ran."""
    return frame["new_expanded_states"] if "new_expanded_states" in frame else None


def per_seed_table(frame: pd.DataFrame, runs: pd.DataFrame) -> pd.DataFrame:
    """One row per run: its final reward, episode reward, success (and how it was acted), total
    expanded and distinct states, CPU seconds, simulator transitions, team steps trained
    (``timesteps``) and both per team step (``cpu_per_decision``, ``transitions_per_decision``), and ``states_ratio``: the states its searches expanded after the first
    iteration over vanilla-UCT's on the same seed (planners; NaN for learners and references)."""
    keep = ["game", "algo", "seed", "final_reward", "episode_reward", "success", "success_by", "plan_success_rate",
            "eval_success_rate", "expanded_states", "distinct_states"]
    table = runs[[c for c in keep if c in runs]].copy()
    # the cost of one team step: for a planner one team decision (a search per robot) with its
    # refits, for a learner one env step of training (the scaling experiment's time axis)
    for col in ("cpu_seconds", "simulator_transitions", "timesteps"):
        table[col] = runs[col] if col in runs else math.nan
    steps = table["timesteps"].where(table["timesteps"] > 0)
    table["cpu_per_decision"] = table["cpu_seconds"] / steps
    table["transitions_per_decision"] = table["simulator_transitions"] / steps
    expanded = pd.Series(dtype=float)
    searched = searched_states(frame)
    if searched is not None:
        later = frame["iteration"] > frame.groupby(["game", "algo", "seed"])["iteration"].transform("min")
        expanded = searched[later].groupby([frame["game"], frame["algo"], frame["seed"]]).sum(min_count=1)
    base = {(g, s): v for (g, a, s), v in expanded.items() if a == STATES_BASELINE}
    table["states_ratio"] = [expanded.get((g, a, s), math.nan) / base.get((g, s), math.nan)
                             if (g, s) in base else math.nan
                             for g, a, s in zip(table["game"], table["algo"], table["seed"])]
    return table.reset_index(drop=True)


def summary_table(runs: pd.DataFrame, algo_order: Sequence[str]) -> pd.DataFrame:
    """Per game and algorithm, over seeds: every metric's mean, IQM and 95% interval (``_mean``,
    ``_iqm``, ``_lo``, ``_hi``; see :func:`bootstrap_interval`, :func:`success_interval`)."""
    rows = []
    metrics = list(METRICS) + [c for c in SUCCESS_RATES if c in runs]
    for game, g in runs.groupby("game", sort=False):
        for algo in [a for a in algo_order if a in set(g["algo"])]:
            r = g[g["algo"] == algo]
            row: dict[str, Any] = {"game": game, "algo": algo, "seeds": len(r)}
            if "success" in r and r["success"].notna().any():
                row["never_succeeded"] = int((r["success"] == 0).sum())
            for m in metrics:
                if m in SUCCESS_RATES:
                    if r[m].isna().all():  # e.g. a learner has no searches to score
                        row[f"{m}_mean"] = row[f"{m}_lo"] = row[f"{m}_hi"] = row[f"{m}_iqm"] = np.nan
                        continue
                    count = SUCCESS_RATES[m][0]
                    episodes = r[count].tolist() if count in r else None
                    mean, lo, hi, n = success_interval(r[m].tolist(), episodes)
                    row[f"{m}_episodes"] = n
                else:
                    mean, lo, hi, _ = bootstrap_interval(r[m].tolist())
                row[f"{m}_mean"], row[f"{m}_lo"], row[f"{m}_hi"] = mean, lo, hi
                row[f"{m}_iqm"] = float(iqm(finite_values(r[m].tolist())))
            rows.append(row)
    return pd.DataFrame(rows)


def _fmt(mean: float, lo: float, hi: float, digits: int) -> str:
    if not np.isfinite(mean):
        return "n/a"
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return f"{mean:,.0f} (1 seed)" if digits == 0 else f"{mean:.{digits}f} (1 seed)"
    if digits == 0:
        return f"{mean:,.0f} [{lo:,.0f}, {hi:,.0f}]"
    return f"{mean:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


#: success rates -> (the column of their episode counts, their label): the greedy policy's
#: episodes (``predict``) and, for planners, the searches' (``plan``)
SUCCESS_RATES = {"eval_success_rate": ("eval_episodes", "success by predict (greedy policy)"),
                 "plan_success_rate": ("plan_episodes", "success by plan (searches)")}
#: metrics whose IQM gets a column of its own next to the mean in results.md (all are in results.csv)
IQM_COLUMNS = ("final_reward", "expanded_states")


def reference_fractions(summary: pd.DataFrame) -> pd.Series:
    """Each row's episode reward as a fraction of its game's reference row (optimal or stated)."""
    from eval.reference import REFERENCE_ALGOS

    ref = summary[summary["algo"].isin(REFERENCE_ALGOS)].groupby("game")["episode_reward_mean"].first()
    return summary["episode_reward_mean"] / summary["game"].map(ref)


def markdown_table(summary: pd.DataFrame, labels: Mapping[str, str]) -> str:
    digits = {"final_reward": 3, "episode_reward": 3, "expanded_states": 0, "distinct_states": 0,
              "simulator_transitions": 0, "cpu_seconds": 1, "wall_time": 1,
              "eval_success_rate": 2, "plan_success_rate": 2}
    metrics = [m for m in digits if f"{m}_mean" in summary]
    fraction = reference_fractions(summary) if "episode_reward_mean" in summary else None
    show_fraction = fraction is not None and bool(np.isfinite(fraction).any())
    head = ["game", "algorithm", "seeds"]
    for m in metrics:
        head.append(METRICS.get(m) or SUCCESS_RATES[m][1])
        if m in IQM_COLUMNS:
            head.append("IQM")
        if m == "episode_reward" and show_fraction:
            head.append("/ reference")
    never = "never_succeeded" in summary
    if never:
        head.append("runs that never succeed")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for i, row in summary.iterrows():
        cells = [labels.get(row["game"], row["game"]), row["algo"], str(int(row["seeds"]))]
        for m in metrics:
            cells.append(_fmt(row[f"{m}_mean"], row[f"{m}_lo"], row[f"{m}_hi"], digits[m]))
            if m in IQM_COLUMNS:
                cells.append(_number(row[f"{m}_iqm"], digits[m]))
            if m == "episode_reward" and show_fraction:
                cells.append(_number(fraction[i], 2))
        if never:
            count = row["never_succeeded"]
            cells.append(f"{int(count)} of {int(row['seeds'])}" if np.isfinite(count) else "n/a")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _number(value: float, digits: int) -> str:
    if not np.isfinite(value):
        return "n/a"
    return f"{value:,.0f}" if digits == 0 else f"{value:.{digits}f}"


# ---------------------------------------------------------------------- figures
def _save(fig, path: pathlib.Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def _by_iteration(frame: pd.DataFrame, column: str) -> pd.DataFrame:
    return frame.groupby("iteration")[column].agg(["mean", "std"]).fillna(0.0)


def smoothed(frame: pd.DataFrame, column: str, window: int) -> pd.Series:
    """``column`` of every run averaged over its last ``window`` iterations (a trailing moving
    average per game, algorithm and seed; the first iterations average what there is)."""
    window = int(window)
    if window < 1:
        raise ValueError(f"smooth must be a whole number of iterations >= 1, got {window!r}")
    ordered = frame.sort_values("iteration", kind="stable")
    keys = [k for k in ("game", "algo", "seed") if k in ordered]
    out = ordered.groupby(keys, sort=False)[column].transform(lambda x: x.rolling(window, min_periods=1).mean())
    return out.reindex(frame.index)


def _light(colour: str, amount: float = 0.6) -> tuple[float, float, float]:
    """``colour`` mixed with ``amount`` of white."""
    from matplotlib.colors import to_rgb

    return tuple(c + (1.0 - c) * amount for c in to_rgb(colour))


def _legend_outside(ax, *args, **kwargs) -> None:
    """The legend right of the axes, where it covers no data."""
    ax.legend(*args, fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0, **kwargs)


def plot_reward(ax, g: pd.DataFrame, algos: Sequence[str], smooth: int = 1,
                reference: tuple[str, float] | None = None) -> None:
    """Normalized reward per iteration: mean over seeds (dotted) and a light +-1 std band clipped
    to the reward's range [0, 1]; each seed's curve first averaged over ``smooth`` iterations;
    ``reference``: ``(label, value)`` of the game's reference row, drawn as a dashed line."""
    from matplotlib.ticker import MaxNLocator

    g = g.assign(normalized_reward=smoothed(g, "normalized_reward", smooth)) if smooth > 1 else g
    for i, algo in enumerate(algos):
        s = _by_iteration(g[g["algo"] == algo], "normalized_reward")
        c = _colour(algo, i)
        ax.plot(s.index, s["mean"], ":", color=c, lw=2, label=algo, marker="." if len(s) < 15 else None)
        ax.fill_between(s.index, (s["mean"] - s["std"]).clip(0, 1), (s["mean"] + s["std"]).clip(0, 1), color=c,
                        alpha=0.10, lw=0)
    if reference is not None and np.isfinite(reference[1]):
        ax.axhline(reference[1], color="0.15", ls="--", lw=1.2, label=reference[0])
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set(xlabel="iteration", ylabel="normalized reward")
    _legend_outside(ax)
    ax.grid(alpha=0.3)


def plot_states(ax, g: pd.DataFrame, algos: Sequence[str]) -> None:
    """Expanded states after each iteration (mean over seeds), one bar per planner: those of the
    earlier iterations in the planner's colour, those of the iteration as a light top of it."""
    from matplotlib.patches import Patch
    from matplotlib.ticker import MaxNLocator

    width = 0.8 / max(len(algos), 1)
    for i, algo in enumerate(algos):
        a = g[g["algo"] == algo]
        total = _by_iteration(a, "expanded_states")["mean"]
        new = _by_iteration(a, "new_expanded_states")["mean"].reindex(total.index).fillna(0.0).clip(upper=total)
        x = total.index.to_numpy(dtype=float) + (i - (len(algos) - 1) / 2) * width
        c = _colour(algo, i)
        ax.bar(x, total - new, width, color=c, label=algo)
        ax.bar(x, new, width, bottom=total - new, color=_light(c), edgecolor=c, linewidth=0.4)
    handles, names = ax.get_legend_handles_labels()
    handles.append(Patch(facecolor=_light("0.3"), edgecolor="0.3", linewidth=0.4))
    names.append("light top: new in the iteration")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set(xlabel="iteration", ylabel="expanded states")
    _legend_outside(ax, handles, names)
    ax.grid(alpha=0.3, axis="y")


#: the x axes of the reward curves: figure kind -> (history column, axis label)
REWARD_AXES = {"reward_vs_expanded": ("expanded_states", "expanded states"),
               "reward_vs_transitions": ("simulator_transitions", "simulator transitions"),
               "reward_vs_cpu": ("cpu_seconds", "CPU seconds learning")}


def plot_reward_vs(ax, g: pd.DataFrame, algos: Sequence[str], column: str = "expanded_states", smooth: int = 1,
                   label: str | None = None) -> None:
    """Normalized reward (mean over seeds) against ``column`` (a count or CPU seconds, mean over
    seeds); a log axis with ticks at 1, 2 and 5 per decade when the values span a decade or more,
    a linear one otherwise."""
    from matplotlib.ticker import FuncFormatter, LogLocator, MaxNLocator, NullFormatter

    g = g.assign(normalized_reward=smoothed(g, "normalized_reward", smooth)) if smooth > 1 else g
    lows, highs = [], []
    for i, algo in enumerate(algos):
        a = g[g["algo"] == algo]
        r = _by_iteration(a, "normalized_reward")
        st = _by_iteration(a, column)
        c = _colour(algo, i)
        ax.plot(st["mean"], r["mean"], "-o", ms=3, color=c, label=algo)
        # the direction of the curve: an open circle at the first iteration, a filled diamond at the last
        ax.plot(st["mean"].iloc[:1], r["mean"].iloc[:1], "o", ms=8, mfc="none", mec=c, mew=1.5)
        ax.plot(st["mean"].iloc[-1:], r["mean"].iloc[-1:], "D", ms=7, color=c)
        lows.append(st["mean"].min())
        highs.append(st["mean"].max())
    low, high = (min(lows), max(highs)) if lows else (1.0, 1.0)
    if low > 0 and high / low >= 10:
        ax.set_xscale("log")
        ax.xaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_minor_formatter(NullFormatter())
    else:
        ax.xaxis.set_major_locator(MaxNLocator(nbins=6))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:,.0f}" if abs(v) >= 10 or v == 0 else f"{v:g}"))
    ax.set(xlabel=f"{label or column} (open circle: first iteration, diamond: last)", ylabel="normalized reward")
    _legend_outside(ax)
    ax.grid(alpha=0.3)


def plot_per_seed(axes, seeds: pd.DataFrame, algos: Sequence[str]) -> None:
    """Two dot plots of one game's runs, one dot per seed (jittered sideways), a bar at the mean:
    the success rate (by plan for planners, by predict for learners) and the ratio of states
    expanded to vanilla-UCT's on the same seed."""
    rng = np.random.default_rng(0)  # the jitter: the same figure from the same CSVs
    panels = [("success", "success per seed (plan / predict)", (-0.05, 1.05)), ("states_ratio", "expanded states / vanilla-UCT's", None)]
    for ax, (column, label, limits) in zip(axes, panels):
        shown = [a for a in algos if column in seeds and seeds.loc[seeds["algo"] == a, column].notna().any()]
        for x, algo in enumerate(shown):
            values = seeds.loc[seeds["algo"] == algo, column].dropna().to_numpy(dtype=float)
            c = _colour(algo, algos.index(algo))
            ax.scatter(x + rng.uniform(-0.18, 0.18, len(values)), values, s=16, color=c, alpha=0.75, lw=0)
            ax.hlines(values.mean(), x - 0.3, x + 0.3, color=c, lw=2)
        ax.set_xticks(range(len(shown)), shown, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(label)
        if limits:
            ax.set_ylim(*limits)
        if column == "states_ratio" and shown:
            ax.axhline(1.0, color="0.5", lw=0.8, ls="--")
        ax.grid(alpha=0.3, axis="y")


def figures(frame: pd.DataFrame, out: pathlib.Path, algo_order: Sequence[str], labels: Mapping[str, str],
            smooth: int = 1, seeds: pd.DataFrame | None = None,
            references: Mapping[str, tuple[str, float]] | None = None) -> list[pathlib.Path]:
    """The figures of every game (module docstring); ``smooth``: iterations each seed's reward
    curve is averaged over (1: none); ``seeds``: :func:`per_seed_table`, for the per-seed figure;
    ``references``: per game ``(label, final reward)`` of its reference row, a line on the reward figure."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    smoothing = f", smoothed over {smooth} iterations" if smooth > 1 else ""
    paths = []
    for game, g in frame.groupby("game", sort=False):
        algos = [a for a in algo_order if a in set(g["algo"])]
        # the paper's bars are the planners' (states their searches expanded); a learner's window
        # of env steps has no expanded states, and its visited states dwarf the searches' counts
        searched = searched_states(g)
        expanded = searched.groupby(g["algo"]).apply(lambda x: x.notna().any()) if searched is not None else {}
        planners = [a for a in algos if bool(expanded.get(a, True))]
        label = labels.get(game, game)
        n_seeds = g.groupby("algo")["seed"].nunique().max()
        panels = [
            ("reward", (8.5, 3.6), lambda ax: plot_reward(ax, g, algos, smooth, (references or {}).get(game)),
             f"{label}: normalized reward (mean +- std over {n_seeds} seeds{smoothing})"),
            ("states", (min(16, max(8.5, 0.08 * g["iteration"].nunique() * len(planners))), 3.8),
             lambda ax: plot_states(ax, g, planners), f"{label}: expanded states of the planners (mean over seeds)"),
        ]
        for kind, (column, axis) in REWARD_AXES.items():
            shown = planners if column == "expanded_states" else algos
            whose = " (planners)" if column == "expanded_states" else ""
            panels.append((kind, (8.5, 3.6), lambda ax, c=column, s=shown, x=axis: plot_reward_vs(ax, g, s, c, smooth, x),
                           f"{label}: reward against {axis}{whose}{smoothing}"))
        for kind, size, draw, title in panels:
            fig, ax = plt.subplots(figsize=size)
            draw(ax)
            ax.set_title(title)
            paths.append(out / f"{game}_{kind}.png")
            _save(fig, paths[-1])
            plt.close(fig)
        if seeds is not None and len(seeds[seeds["game"] == game]):
            fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
            plot_per_seed(axes, seeds[seeds["game"] == game], algos)
            fig.suptitle(f"{label}: each seed's run (dots; bar: mean over {n_seeds} seeds)")
            paths.append(out / f"{game}_per_seed.png")
            _save(fig, paths[-1])
            plt.close(fig)
    return paths


PROFILE_FIGURE = "across_games_profiles.png"


def across_games(seeds: pd.DataFrame, algos: Sequence[str]) -> dict[str, Any]:
    """Normalised scores and rliable's aggregates over the games (eval/aggregate.py), Q-CP's
    probability of improvement over each other algorithm; empty without random-UCT or reference rows."""
    if not {"episode_reward", "seed"} <= set(seeds) or "qcp" not in set(algos):
        return {}
    return aggregates(seeds, algos, versus="qcp")


def plot_profiles(ax, across: Mapping[str, Any]) -> None:
    """Performance profiles: the fraction of all games' runs whose normalised score exceeds tau."""
    taus = across["profiles"]["tau"]
    for i, algo in enumerate(across["aggregates"]):
        ax.plot(taus, across["profiles"][algo], color=_colour(algo, i), label=algo, drawstyle="steps-post")
    ax.set(xlabel=f"normalised score tau (0 = {across['floor_algo']}, 1 = reference)",
           ylabel="fraction of runs with score > tau", ylim=(-0.02, 1.02))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def profile_figure(across: Mapping[str, Any], folder: pathlib.Path) -> pathlib.Path:
    """figures/across_games_profiles.png: each algorithm's performance profile over all games' runs."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4))
    plot_profiles(ax, across)
    ax.set_title(f"All games: performance profiles ({len(across['games'])} games, normalised scores)")
    path = pathlib.Path(folder) / PROFILE_FIGURE
    _save(fig, path)
    plt.close(fig)
    return path


def timing_summary(frame: pd.DataFrame, runs: pd.DataFrame, sweep_wall: float | None) -> dict[str, Any]:
    """Where the time goes: run time per game x algorithm (sum over seeds), sweep wall time."""
    if "cpu_time" not in runs:
        runs = runs.assign(cpu_time=np.nan)
    by = runs.groupby(["game", "algo"]).agg(sum=("wall_time", "sum"), mean=("wall_time", "mean"),
                                            count=("wall_time", "count"), cpu=("cpu_time", "mean"))
    return {
        "sweep_wall_time_s_this_invocation": sweep_wall,
        "total_run_time_s": float(runs["wall_time"].sum()),
        "total_cpu_time_s": float(runs["cpu_time"].sum()),
        "by_game_s": {k: float(v) for k, v in runs.groupby("game")["wall_time"].sum().items()},
        "by_game_algo": [{"game": g, "algo": a, "total_s": float(r["sum"]), "mean_per_run_s": float(r["mean"]),
                          "mean_cpu_per_run_s": float(r["cpu"]), "runs": int(r["count"])} for (g, a), r in by.iterrows()],
        "learning_time_s": float(frame["iteration_time"].sum()),
    }


def timing_markdown(t: Mapping[str, Any]) -> str:
    lines = ["| game | algorithm | runs | mean wall per run (s) | mean CPU per run (s) | total wall (s) |",
             "|---|---|---|---|---|---|"]
    for r in t["by_game_algo"]:
        lines.append(f"| {r['game']} | {r['algo']} | {r['runs']} | {r['mean_per_run_s']:.1f} | "
                     f"{r['mean_cpu_per_run_s']:.1f} | {r['total_s']:.1f} |")
    lines.append("")
    invocations = t.get("invocations") or []
    if len(invocations) > 1:
        sweep = (f"; the sweeps' wall time over its {len(invocations)} invocations (resumed): "
                 f"{t['sweep_wall_time_s_all_invocations']:.1f} s ("
                 + ", ".join(f"{i['wall_time_s']:.0f} s for {i['runs']} runs" for i in invocations) + ").")
    elif invocations:
        sweep = f"; the sweep's wall time: {invocations[0]['wall_time_s']:.1f} s for {invocations[0]['runs']} runs."
    else:
        sweep = "."
    lines.append(f"Sum of run times: {t['total_run_time_s']:.1f} s wall, {t['total_cpu_time_s']:.1f} s CPU (learning "
                 f"{t['learning_time_s']:.1f} s, the rest is set-up and the evaluation episodes){sweep}")
    return "\n".join(lines) + "\n"


def order_games(frame: pd.DataFrame, game_order: Sequence[str]) -> pd.DataFrame:
    """Rows sorted by game (in ``game_order``, the config's), algorithm, seed, iteration."""
    rank = {g: i for i, g in enumerate(game_order)}
    key = frame["game"].map(lambda g: rank.get(g, len(rank)))
    return frame.assign(_g=key).sort_values(["_g", "algo", "seed", "iteration"], kind="stable").drop(columns="_g")


#: the small outputs of a run that describe it whole (committed for the run of record under
#: docs/results/, from which :func:`render_report` writes results.md and claims.md again)
SMALL_OUTPUTS = ("results.csv", "per_seed.csv", "claims.json", "timing.json", "experiment.json", "marl_eval.json")
#: small outputs only some experiments write (the scaling experiment's, eval/scaling.py), copied when present
OPTIONAL_OUTPUTS = ("scaling.csv", "scaling.json")
#: the figures of a game, in the order results.md shows them
FIGURE_KINDS = ("reward", "states", *REWARD_AXES, "per_seed")


def write_report(frame: pd.DataFrame, out: pathlib.Path, *, algo_order: Sequence[str], labels: Mapping[str, str],
                 final_iterations: int, sweep_wall: float | None = None, claims: Sequence[Mapping] | None = None,
                 smooth: int = 1, reference: pd.DataFrame | None = None, runs_done: int | None = None) -> dict[str, Any]:
    """results.csv, runs_summary.csv, per_seed.csv, timing.json, claims.json, the figures (``smooth``:
    see :func:`figures`), then results.md and claims.md rendered from those files
    (:func:`render_report`). ``reference``: the games' reference rows
    (:func:`eval.reference.reference_runs`), listed after the algorithms with every algorithm's
    episode reward as a fraction of theirs. ``sweep_wall`` / ``runs_done``: this invocation's wall
    time and runs, appended to timing.json's invocations (a run of record made in parts adds up)."""
    from eval.reference import REFERENCE_ALGOS

    out = pathlib.Path(out)
    frame = order_games(frame, list(labels))
    runs = per_run(frame, final_iterations)
    if reference is not None and len(reference):
        rank = {g: i for i, g in enumerate(labels)}
        runs = pd.concat([runs, reference.drop(columns=["env", "reference_hash"], errors="ignore")],
                         ignore_index=True)
        runs = runs.iloc[runs["game"].map(lambda g: rank.get(g, len(rank))).argsort(kind="stable")]
        runs[["success", "success_by"]] = [run_success(row) for row in runs.to_dict("records")]
    summary = summary_table(runs, [*algo_order, *REFERENCE_ALGOS])
    summary.insert(1, "label", summary["game"].map(lambda g: labels.get(g, g)))
    if "reference" in runs:  # what each reference row is, for the table's note
        described = runs.dropna(subset=["reference"]).groupby("game")["reference"].first()
        summary["reference"] = [described.get(g) if a in REFERENCE_ALGOS else None
                                for g, a in zip(summary["game"], summary["algo"])]
    order = {a: i for i, a in enumerate([*algo_order, *REFERENCE_ALGOS])}
    seeds = per_seed_table(frame, runs)
    seeds = seeds.iloc[np.lexsort((seeds["seed"], seeds["algo"].map(lambda a: order.get(a, len(order))),
                                   seeds["game"].map(lambda g: list(labels).index(g) if g in labels else len(labels))))]
    atomic_write_text(out / "results.csv", summary.to_csv(index=False))
    atomic_write_text(out / "runs_summary.csv", runs.drop(columns=["reference"], errors="ignore").to_csv(index=False))
    atomic_write_text(out / "per_seed.csv", seeds.to_csv(index=False))
    references = {}
    if reference is not None and len(reference):
        for game, r in reference.groupby("game"):
            name = "exact optimum" if (r["algo"] == "optimal").all() else "stated reference"
            references[game] = (name, float(r["final_reward"].mean()))
    figs = figures(frame, out / "figures", algo_order, labels, smooth=smooth, seeds=seeds, references=references)
    algos = [a for a in algo_order if a in set(seeds["algo"])]
    across = across_games(seeds, algos)
    if across.get("aggregates"):
        figs.append(profile_figure(across, out / "figures"))
    env_ids = frame.groupby("game")["env"].first().to_dict() if "env" in frame else {}
    atomic_write_text(out / MARL_EVAL_FILE, json.dumps(marl_eval_record(seeds, algos, labels, env_ids, frame)) + "\n")
    timing = timing_summary(frame, runs[~runs["algo"].isin(REFERENCE_ALGOS)], sweep_wall)
    timing["invocations"] = _previous_invocations(out)
    if sweep_wall is not None:
        timing["invocations"].append({"runs": runs_done, "wall_time_s": round(float(sweep_wall), 1)})
    timing["sweep_wall_time_s_all_invocations"] = round(sum(i["wall_time_s"] for i in timing["invocations"]), 1)
    atomic_write_text(out / "timing.json", json.dumps(timing, indent=2) + "\n")
    if claims is not None:
        atomic_write_text(out / "claims.json", json.dumps(list(claims), indent=2) + "\n")
    render_report(out)
    return {"summary": summary, "runs": runs, "seeds": seeds, "figures": figs, "timing": timing,
            "table": markdown_table(summary, labels)}


def _previous_invocations(out: pathlib.Path) -> list[dict[str, Any]]:
    try:
        return list(json.loads((out / "timing.json").read_text()).get("invocations", []))
    except (OSError, ValueError, AttributeError):
        return []


def _record_tables(folder: pathlib.Path) -> tuple[pd.DataFrame, pd.DataFrame, list, dict]:
    """A run folder's results.csv, per_seed.csv, claims.json (``[]`` without) and experiment.json
    (``{}`` without): what results.md and the leaderboard are rendered from."""
    claims_path, experiment_path = folder / "claims.json", folder / "experiment.json"
    return (pd.read_csv(folder / "results.csv"), pd.read_csv(folder / "per_seed.csv"),
            json.loads(claims_path.read_text()) if claims_path.is_file() else [],
            json.loads(experiment_path.read_text()) if experiment_path.is_file() else {})


def run_header(experiment: Mapping[str, Any], seeds: pd.DataFrame) -> str:
    """The first line of results.md and claims.md: what kind of run this is, on which seeds, and what
    was done to its files after the run (experiment.json's ``amended``, e.g. columns renamed)."""
    header = _run_kind(experiment, seeds)
    amended = experiment.get("amended")
    if isinstance(amended, str) and amended:
        header = f"{header} *Amended after the run:* {amended}"
    left_out = runs_left_out(experiment, seeds)
    if left_out:
        shown = ", ".join(left_out[:5]) + (f" and {len(left_out) - 5} more" if len(left_out) > 5 else "")
        header += (f" **{len(left_out)} of {experiment['runs']} planned runs are left out of every table** ({shown}): "
                   "their CSVs are missing or failed their check (`python -m eval report` names why; "
                   "`python -m eval paper --out DIR` redoes them).")
    return header


def runs_left_out(experiment: Mapping[str, Any], seeds: pd.DataFrame) -> list[str]:
    """The planned runs (experiment.json: every game x algorithm x run seed) with no row in per_seed.csv,
    as ``game/algo/seed``: a report must say when it rests on fewer runs than were planned."""
    games, algos, run_seeds = (experiment.get(k) for k in ("games", "algorithms", "run_seeds"))
    if not (isinstance(games, list) and isinstance(algos, list) and isinstance(run_seeds, list)) \
            or experiment.get("runs") != len(games) * len(algos) * len(run_seeds):
        return []  # an older record that does not list its plan: nothing to compare against
    have = set(zip(seeds["game"].astype(str), seeds["algo"].astype(str), seeds["seed"].astype(int))) if len(seeds) else set()
    return [f"{g}/{a}/{s}" for g in games for a in algos for s in run_seeds if (str(g), str(a), int(s)) not in have]


def _run_kind(experiment: Mapping[str, Any], seeds: pd.DataFrame) -> str:
    from eval.configs import describe_seeds, run_seed_set, seed_sets

    config = experiment.get("config") or {}
    shown = describe_seeds(sorted(set(seeds["seed"].astype(int)))) if len(seeds) else "none"
    n = seeds["seed"].nunique() if len(seeds) else 0
    if experiment.get("quick"):
        return (f"**Quick smoke run** (`--quick`, CI-sized: {n} seeds, 2-3 iterations, small searches). It checks "
                "that the pipeline runs end to end; its numbers and verdicts are not a reproduction of the paper.")
    if not config:
        return f"Seeds {shown} ({n} seeds)."
    try:
        name, sets = run_seed_set(config), seed_sets(config)
    except ValueError:
        return f"Seeds {shown} ({n} seeds)."
    other = "tuning" if name == "evaluation" else "evaluation"
    if sets[name] == sets[other]:
        return f"Seeds {shown} ({n} seeds; the experiment keeps no tuning seeds apart)."
    commit = experiment.get("git_commit")
    made = f", made at commit {commit[:10]}" if commit else ""
    if name == "evaluation":
        return (f"**Evaluation seeds** {shown} ({n} seeds){made}. Every setting was chosen on the tuning seeds "
                f"{describe_seeds(sets['tuning'])}; these verdicts are reported as they came.")
    return (f"**Tuning seeds** {shown} ({n} seeds){made}: the seeds settings are chosen on, not the run of "
            f"record (evaluation seeds {describe_seeds(sets['evaluation'])}).")


def per_seed_markdown(seeds: pd.DataFrame, labels: Mapping[str, str]) -> str:
    """Per game and algorithm, every seed's success and states ratio, in seed order."""
    def cells(values: pd.Series, digits: int) -> str:
        return " ".join("-" if not np.isfinite(v) else f"{v:.{digits}f}".rstrip("0").rstrip(".") or "0"
                        for v in values.to_numpy(dtype=float))

    lines = []
    for game, g in seeds.groupby("game", sort=False):
        order = list(dict.fromkeys(g["algo"]))
        first = g.sort_values("seed")["seed"].astype(int)
        lines += [f"**{labels.get(game, game)}** (seeds {first.min()}..{first.max()} in order)", "",
                  "| algorithm | success by | success per seed | runs that never succeed | expanded states / vanilla-UCT's per seed |",
                  "|---|---|---|---|---|"]
        for algo in order:
            r = g[g["algo"] == algo].sort_values("seed")
            how = next((h for h in r["success_by"].dropna() if h), "") if "success_by" in r else ""
            never = int((r["success"] == 0).sum()) if r["success"].notna().any() else None
            ratio = r["states_ratio"] if r["states_ratio"].notna().any() else None
            lines.append(f"| {algo} | {how or 'n/a'} | {cells(r['success'], 2) if r['success'].notna().any() else 'n/a'} | "
                         f"{'n/a' if never is None else f'{never} of {len(r)}'} | "
                         f"{'n/a' if ratio is None else cells(ratio, 2)} |")
        lines.append("")
    return "\n".join(lines)


#: claims.md's title (a page of its own on the docs site; results.md holds the same text under its H2)
CLAIMS_TITLE = "# Claims"


def page_title(title: str, experiment: Mapping[str, Any]) -> str:
    """A results page's H1: ``title`` for the paper's experiment, with the experiment's name for any
    other, so that the paper's and the scaling record's pages differ on the docs site's menu."""
    config = experiment.get("config") if isinstance(experiment, Mapping) else None
    name = config.get("experiment") if isinstance(config, Mapping) else None
    return title if name in (None, "paper") else f"{title}: the {name} experiment"


def claims_page(text: str, experiment: Mapping[str, Any] | None = None) -> str:
    """claims.md's text: :func:`eval.claims.claims_markdown`'s under :data:`CLAIMS_TITLE` (named by
    :func:`page_title`)."""
    return f"{page_title(CLAIMS_TITLE, experiment or {})}\n\n{text}"


def render_report(folder: pathlib.Path) -> str:
    """results.md and claims.md of a run folder, written from its small outputs alone
    (:data:`SMALL_OUTPUTS` and ``figures/``): the same files give the same text, so a committed
    run of record (docs/results/) can be checked against its data. Returns results.md's text."""
    from eval.claims import claims_markdown
    from eval.reference import REFERENCE_ALGOS

    folder = pathlib.Path(folder)
    summary, seeds, claims, experiment = _record_tables(folder)
    timing = json.loads((folder / "timing.json").read_text())
    labels = dict(zip(summary["game"], summary["label"])) if "label" in summary else {}
    header = run_header(experiment, seeds)
    config = experiment.get("config") or {}
    title = "The experiment's claims" if isinstance(config, dict) and config.get("claims") else "The paper's claims"
    claims_md = claims_markdown(claims, header, title=title) if claims else ""
    text = [page_title("# Results", experiment), "", header, "",
            "Means over seeds with 95 % percentile bootstrap intervals over seeds (10,000 resamples, fixed seed; "
            "the seed is the unit, success rates included); IQM = interquartile mean over seeds "
            "(docs/benchmark.md, \"Intervals\"). Final normalized reward = mean over the last iterations of each run; "
            "expanded states (planners: the paper's count), distinct states, simulator transitions and CPU seconds "
            "learning at the end of the run (docs/metrics.md defines each); wall time = the run's time in its worker; "
            "success by plan = the episodes acted by a planner's searches, by predict = by the greedy policy.", "",
            markdown_table(summary, labels), ""]
    if "reference" in summary and summary["reference"].notna().any():
        described = summary.dropna(subset=["reference"])
        text += ["Reference rows: " + "; ".join(f"{labels.get(g, g)}: {d}" for g, d in
                                                 zip(described["game"], described["reference"]))
                 + ". Episode reward = mean per-step reward over full evaluation episodes, those acted by the "
                 "searches (plan) for a planner, by the greedy policy (predict) for a learner; \"/ reference\" = "
                 "that reward as a fraction of its game's reference row (docs/benchmark.md, \"Reference rows\").",
                 ""]
    algos = [a for a in dict.fromkeys(summary["algo"]) if a not in REFERENCE_ALGOS]
    across_md = aggregates_markdown(across_games(seeds, algos), labels)
    if across_md:
        text += [across_md]
    text += ["## Per seed", "", "Each run's success rate (by plan for planners, by predict for learners) and the states "
             "its searches expanded after the first iteration over vanilla-UCT's on the same seed (per_seed.csv).", "",
             per_seed_markdown(seeds, labels)]
    games = list(dict.fromkeys(summary["game"]))
    figs = [f"{g}_{k}.png" for g in games for k in FIGURE_KINDS if (folder / "figures" / f"{g}_{k}.png").is_file()]
    figs += [PROFILE_FIGURE] if (folder / "figures" / PROFILE_FIGURE).is_file() else []
    text += ["## Figures", ""] + [f"![{name[:-4]}](figures/{name})" for name in figs]
    from eval.scaling import scaling_markdown

    scaling_md = scaling_markdown(folder)
    if scaling_md:
        text += ["", scaling_md]
    text += ["", "## Time", "", timing_markdown(timing)]
    if claims_md:
        text += ["", claims_md.split("\n", 2)[2] if claims_md.startswith(header) else claims_md]
    result = "\n".join(text) + "\n"
    try:  # the two reports of one run, or neither (a full disk must not leave new claims beside old results)
        atomic_write_text(folder / "results.md", result)
        if claims_md:
            atomic_write_text(folder / "claims.md", claims_page(claims_md, experiment))
    except OSError:
        for name in ("results.md", "claims.md"):
            (folder / name).unlink(missing_ok=True)
        raise
    return result


#: the leaderboard's tables have at most this many columns (they fit a laptop screen: furo's content
#: column is about 46em wide at 1280 px)
LEADERBOARD_COLUMNS = 5


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    assert len(head) <= LEADERBOARD_COLUMNS, head
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head), *("| " + " | ".join(r) + " |" for r in rows)]


def leaderboard_markdown(folder: pathlib.Path, results_link: str = "results.md", claims_link: str = "claims.md",
                         title: str = "# Leaderboard") -> str:
    """A short view of a run folder's results (the run of record: docs/results/) that fits a laptop
    screen: across games (ranked by IQM of the normalised score), per game (ranked by episode reward,
    the reference row first) and the claims' verdicts, in tables of at most
    :data:`LEADERBOARD_COLUMNS` short columns, with results.md's formatters and aggregates (the same
    strings as results.md's) and links to the full ``results_link`` and ``claims_link``."""
    from eval.claims import headline, verdict_counts
    from eval.reference import REFERENCE_ALGOS

    folder = pathlib.Path(folder)
    summary, seeds, claims, experiment = _record_tables(folder)
    labels = dict(zip(summary["game"], summary["label"])) if "label" in summary else {}
    games = list(dict.fromkeys(summary["game"]))
    envs = {key: game.get("env") for key, game in ((experiment.get("config") or {}).get("games") or {}).items()}
    for claim in claims:
        envs.setdefault(claim.get("game"), claim.get("env"))
    version = (experiment.get("versions") or {}).get("qcp-bench")
    commit = experiment.get("git_commit")
    header = run_header(experiment, seeds)
    made = ", ".join(x for x in (f"qcp-bench {version}" if version else "",
                                 f"commit {commit[:10]}" if commit and commit[:10] not in header else "") if x)
    ran = ", ".join(f"{labels.get(g, g)} `{envs[g]}`" for g in games if envs.get(g))
    text = [title, "", header, "",
            f"Made with {made or 'an unrecorded version'}; the games and the env ids it ran: {ran or 'not recorded'}. "
            f"The full tables: [results]({results_link}) (every metric, per seed, figures, time) and "
            f"[claims]({claims_link}) (every test with its interval).", ""]

    algos = [a for a in dict.fromkeys(summary["algo"]) if a not in REFERENCE_ALGOS]
    across = across_games(seeds, algos)
    if across.get("aggregates"):
        ranked = sorted(across["aggregates"], key=lambda a: -across["aggregates"][a]["iqm"][0])
        versus = across["versus"]
        rows = [[str(i), a, score_interval_text(across["aggregates"][a]["iqm"]),
                 score_interval_text(across["aggregates"][a]["optimality_gap"]),
                 score_interval_text(across["improvement"][a]) if a in across["improvement"] else "-"]
                for i, a in enumerate(ranked, 1)]
        text += ["## Across games", "",
                 f"Normalised score per run: 0 = {across['floor_algo']}'s mean, 1 = the game's reference row; "
                 f"IQM and optimality gap over all {len(across['games'])} games' runs with 95 % stratified bootstrap "
                 f"intervals; P({versus} > it) = the probability that a {versus} run scores above its run on the same "
                 "game (as in results.md, \"Across games\").", "",
                 *_table(["rank", "algorithm", "IQM [95 %]", "optimality gap", f"P({versus} > it)"], rows), ""]

    fraction = reference_fractions(summary) if "episode_reward_mean" in summary else pd.Series(np.nan, summary.index)
    text += ["## Per game", "",
             "Episode reward = mean per-step reward over full evaluation episodes, mean over seeds [95 % interval]; "
             "\"/ reference\" = its fraction of the reference row's; success = the success rate, by the searches "
             "(plan) for a planner, by the greedy policy (predict) for a learner.", ""]
    for game in games:
        g = summary[summary["game"] == game]
        ref = g[g["algo"].isin(REFERENCE_ALGOS)]
        rest = g[~g["algo"].isin(REFERENCE_ALGOS)].sort_values("episode_reward_mean", ascending=False, kind="stable")
        rows = []
        for rank, (i, row) in zip(["ref"] * len(ref) + [str(k) for k in range(1, len(rest) + 1)],
                                  [*ref.iterrows(), *rest.iterrows()]):
            success = "n/a"
            for col, how in (("plan_success_rate", "plan"), ("eval_success_rate", "predict")):
                if np.isfinite(row.get(f"{col}_mean", np.nan)):
                    success = f"{_number(row[f'{col}_mean'], 2)} ({how})"
                    break
            rows.append([rank, str(row["algo"]),
                         _fmt(row["episode_reward_mean"], row["episode_reward_lo"], row["episode_reward_hi"], 3),
                         _number(fraction[i], 2), success])
        text += [f"### {labels.get(game, game)}", "",
                 *_table(["rank", "algorithm", "episode reward [95 %]", "/ reference", "success"], rows), ""]

    if claims:
        main = headline(claims)
        shown = [c for c in main if "game" in c]  # the claims of the games this run ran
        text += ["## The paper's claims", "",
                 f"{len(main)} claims decided on the headline Q-CP: "
                 + ", ".join(f"{n} {v}" for v, n in verdict_counts(main).items())
                 + (f" ({len(main) - len(shown)} of games not run, not listed)" if len(shown) < len(main) else "")
                 + f". Each claim's test and interval, and the same claims on the paper's Q-CP (GMR): "
                 f"[claims]({claims_link}).", "",
                 *_table(["game", "claim", "verdict"],
                         [[labels.get(c["game"], c["game"]), c["claim"], f"**{c['verdict']}**"] for c in shown]), ""]
    return "\n".join(text)


__all__ = ["Estimate", "bootstrap_interval", "wilson_interval", "success_interval", "iqm", "per_run", "summary_table",
           "markdown_table", "figures", "plot_reward", "plot_states", "plot_reward_vs", "plot_per_seed", "plot_profiles", "across_games", "smoothed",
           "write_report", "render_report", "run_header", "per_seed_table", "run_success", "timing_summary",
           "SMALL_OUTPUTS", "OPTIONAL_OUTPUTS", "FIGURE_KINDS", "leaderboard_markdown", "LEADERBOARD_COLUMNS",
           "claims_page", "CLAIMS_TITLE"]
