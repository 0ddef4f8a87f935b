"""From the combined metrics to the paper's figures, a results table and a timing summary.

Per game (PNG, matplotlib Agg):

* ``<game>_reward.png``: normalized reward per iteration, mean over seeds (dotted line) with a
  +-1 std band, one colour per algorithm (Figs. 2a-4a);
* ``<game>_states.png``: bars of the total explored states after each iteration (mean over seeds),
  one bar per algorithm per iteration, the states new in that iteration as a grey top (Figs. 2b-4b);
* ``<game>_reward_vs_states.png``: normalized reward against explored states (the trade-off).

``results.md`` / ``results.csv``: per game and algorithm, means and 95% confidence intervals
(Student t over seeds) of the final normalized reward (mean over the last ``final_iterations``
iterations of each run), total explored states, simulator steps and wall time.
"""

from __future__ import annotations

import io
import math
import pathlib
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from eval.experiment import atomic_write_bytes, atomic_write_text

#: table metrics: column -> (label, how a run's value is taken from its rows)
METRICS = {
    "final_reward": "final normalized reward",
    "explored_states": "explored states",
    "simulator_steps": "simulator steps",
    "wall_time": "wall time (s)",
}
PALETTE = {"qcp": "tab:red", "td-search": "tab:green", "vanilla-uct": "tab:blue", "random-uct": "tab:orange",
           "dqn": "tab:purple", "ppo": "tab:brown"}


def _colour(algo: str, i: int) -> str:
    return PALETTE.get(algo, f"C{i % 10}")


def t_interval(values: Sequence[float], confidence: float = 0.95) -> tuple[float, float, float, int]:
    """``(mean, lo, hi, n)``: the mean and its Student-t confidence interval over the values
    (lo = hi = mean for a single value, NaN for none)."""
    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    n = len(x)
    if n == 0:
        return math.nan, math.nan, math.nan, 0
    mean = float(x.mean())
    if n == 1:  # no interval from one value
        return mean, math.nan, math.nan, 1
    from scipy import stats

    half = float(stats.t.ppf(0.5 + confidence / 2, n - 1) * x.std(ddof=1) / math.sqrt(n))
    return mean, mean - half, mean + half, n


def per_run(frame: pd.DataFrame, final_iterations: int) -> pd.DataFrame:
    """One row per run: final reward (mean of the last ``final_iterations`` iterations), totals."""
    rows = []
    for (game, algo, seed), g in frame.groupby(["game", "algo", "seed"], sort=False):
        g = g.sort_values("iteration")
        k = max(1, min(final_iterations, len(g)))
        last = g.iloc[-1]
        row = {"game": game, "algo": algo, "seed": seed,
               "final_reward": float(g["normalized_reward"].iloc[-k:].mean()),
               "explored_states": float(last["explored_states"]),
               "simulator_steps": float(last["simulator_steps"]),
               "wall_time": float(last.get("run_time", g["iteration_time"].sum())),
               "iterations": len(g)}
        for col in ("eval_success_rate", "eval_reward", "cpu_time"):
            if col in g:
                row[col] = float(last[col])
        rows.append(row)
    return pd.DataFrame(rows)


def summary_table(runs: pd.DataFrame, algo_order: Sequence[str]) -> pd.DataFrame:
    """Mean and 95% CI over seeds of every metric, per game and algorithm."""
    rows = []
    metrics = list(METRICS) + [c for c in ("eval_success_rate",) if c in runs]
    for game, g in runs.groupby("game", sort=False):
        for algo in [a for a in algo_order if a in set(g["algo"])]:
            r = g[g["algo"] == algo]
            row: dict[str, Any] = {"game": game, "algo": algo, "seeds": len(r)}
            for m in metrics:
                mean, lo, hi, _ = t_interval(r[m].tolist())
                row[f"{m}_mean"], row[f"{m}_lo"], row[f"{m}_hi"] = mean, lo, hi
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


def markdown_table(summary: pd.DataFrame, labels: Mapping[str, str]) -> str:
    digits = {"final_reward": 3, "explored_states": 0, "simulator_steps": 0, "wall_time": 1, "eval_success_rate": 2}
    metrics = [m for m in digits if f"{m}_mean" in summary]
    head = ["game", "algorithm", "seeds"] + [METRICS.get(m, "greedy success rate") for m in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, row in summary.iterrows():
        cells = [labels.get(row["game"], row["game"]), row["algo"], str(int(row["seeds"]))]
        cells += [_fmt(row[f"{m}_mean"], row[f"{m}_lo"], row[f"{m}_hi"], digits[m]) for m in metrics]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------- figures
def _save(fig, path: pathlib.Path) -> None:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def _by_iteration(frame: pd.DataFrame, column: str) -> pd.DataFrame:
    return frame.groupby("iteration")[column].agg(["mean", "std"]).fillna(0.0)


def figures(frame: pd.DataFrame, out: pathlib.Path, algo_order: Sequence[str], labels: Mapping[str, str]) -> list[pathlib.Path]:
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch
    from matplotlib.ticker import MaxNLocator

    paths = []
    for game, g in frame.groupby("game", sort=False):
        algos = [a for a in algo_order if a in set(g["algo"])]
        label = labels.get(game, game)
        n_seeds = g.groupby("algo")["seed"].nunique().max()

        # (a) reward: dotted mean line, std band
        fig, ax = plt.subplots(figsize=(7, 3.6))
        for i, algo in enumerate(algos):
            s = _by_iteration(g[g["algo"] == algo], "normalized_reward")
            c = _colour(algo, i)
            ax.plot(s.index, s["mean"], ":", color=c, lw=2, label=algo, marker="." if len(s) < 15 else None)
            ax.fill_between(s.index, s["mean"] - s["std"], s["mean"] + s["std"], color=c, alpha=0.18, lw=0)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set(xlabel="iteration", ylabel="normalized reward",
               title=f"{label}: normalized reward (mean +- std over {n_seeds} seeds)")
        ax.legend(fontsize=8, ncol=min(len(algos), 3))
        ax.grid(alpha=0.3)
        paths.append(out / f"{game}_reward.png")
        _save(fig, paths[-1])
        plt.close(fig)

        # (b) explored states: total per iteration, the states new in it as a grey top
        fig, ax = plt.subplots(figsize=(min(16, max(7, 0.08 * g["iteration"].nunique() * len(algos))), 3.8))
        width = 0.8 / max(len(algos), 1)
        for i, algo in enumerate(algos):
            a = g[g["algo"] == algo]
            total = _by_iteration(a, "explored_states")["mean"]
            new = _by_iteration(a, "new_states")["mean"].reindex(total.index).fillna(0.0)
            x = total.index.to_numpy(dtype=float) + (i - (len(algos) - 1) / 2) * width
            ax.bar(x, total - new, width, color=_colour(algo, i), label=algo)
            ax.bar(x, new, width, bottom=total - new, color="0.65", edgecolor="none")
        handles, names = ax.get_legend_handles_labels()
        handles.append(Patch(color="0.65"))
        names.append("new in the iteration")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set(xlabel="iteration", ylabel="explored states",
               title=f"{label}: explored states (mean over seeds; grey: new in the iteration)")
        ax.legend(handles, names, fontsize=8, ncol=min(len(algos) + 1, 3))
        ax.grid(alpha=0.3, axis="y")
        paths.append(out / f"{game}_states.png")
        _save(fig, paths[-1])
        plt.close(fig)

        # (c) reward against explored states
        fig, ax = plt.subplots(figsize=(7, 3.6))
        for i, algo in enumerate(algos):
            a = g[g["algo"] == algo]
            r = _by_iteration(a, "normalized_reward")
            st = _by_iteration(a, "explored_states")
            ax.plot(st["mean"], r["mean"], "-o", ms=3, color=_colour(algo, i), label=algo)
        ax.set(xlabel="explored states", ylabel="normalized reward", title=f"{label}: reward against explored states")
        ax.set_xscale("symlog", linthresh=10)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        paths.append(out / f"{game}_reward_vs_states.png")
        _save(fig, paths[-1])
        plt.close(fig)
    return paths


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
    wall = t.get("sweep_wall_time_s_this_invocation")
    lines.append("")
    lines.append(f"Sum of run times: {t['total_run_time_s']:.1f} s wall, {t['total_cpu_time_s']:.1f} s CPU (learning {t['learning_time_s']:.1f} s, the rest "
                 "is set-up and the greedy evaluation episodes)"
                 + (f"; wall time of this invocation: {wall:.1f} s." if wall is not None else "."))
    return "\n".join(lines) + "\n"


def order_games(frame: pd.DataFrame, game_order: Sequence[str]) -> pd.DataFrame:
    """Rows sorted by game (in ``game_order``, the config's), algorithm, seed, iteration."""
    rank = {g: i for i, g in enumerate(game_order)}
    key = frame["game"].map(lambda g: rank.get(g, len(rank)))
    return frame.assign(_g=key).sort_values(["_g", "algo", "seed", "iteration"], kind="stable").drop(columns="_g")


def write_report(frame: pd.DataFrame, out: pathlib.Path, *, algo_order: Sequence[str], labels: Mapping[str, str],
                 final_iterations: int, sweep_wall: float | None = None, claims_md: str = "") -> dict[str, Any]:
    out = pathlib.Path(out)
    frame = order_games(frame, list(labels))
    runs = per_run(frame, final_iterations)
    summary = summary_table(runs, algo_order)
    atomic_write_text(out / "results.csv", summary.to_csv(index=False))
    atomic_write_text(out / "runs_summary.csv", runs.to_csv(index=False))
    figs = figures(frame, out / "figures", algo_order, labels)
    timing = timing_summary(frame, runs, sweep_wall)
    table = markdown_table(summary, labels)
    text = ["# Results", "",
            f"Means over seeds with 95% confidence intervals (Student t). Final normalized reward = mean "
            f"over the last {final_iterations} iterations of each run; explored states and simulator steps at "
            "the end of the run; wall time = the run's time in its worker.", "", table, "",
            "## Figures", ""]
    text += [f"![{p.stem}](figures/{p.name})" for p in figs]
    text += ["", "## Time", "", timing_markdown(timing)]
    if claims_md:
        text += ["", claims_md]
    atomic_write_text(out / "results.md", "\n".join(text) + "\n")
    return {"summary": summary, "runs": runs, "figures": figs, "timing": timing, "table": table}


__all__ = ["t_interval", "per_run", "summary_table", "markdown_table", "figures", "write_report", "timing_summary"]
