"""The scaling experiment's outputs (eval/experiments/scaling.yaml): quantities against team size.

Written by ``python -m eval paper`` (and ``eval report``) when the experiment's games carry
``team_size``, from the run folder's per_seed.csv:

* ``scaling.csv``: per team size N and algorithm, the mean and 95 % bootstrap interval over seeds
  of the final reward, the episode reward, the success rate (by plan for a planner, by predict
  for a learner), the expanded states, the simulator transitions, the CPU seconds and the
  transitions per team decision and the states ratio to vanilla-UCT; and per size the paired
  (seed by seed) Q-CP - vanilla-UCT differences of success and final reward;
* ``scaling.json``: each planner's fitted time exponent (the log-log slope on N of its mean CPU
  per team decision, with a 95 % interval, sizes resampled independently), the trend of the
  states ratio per doubling of N, the exact optimum's rows (where value iteration was run) and
  where value iteration stops and why;
* ``figures/scaling_states_ratio.png``, ``figures/scaling_success.png`` and
  ``figures/scaling_time.png`` (log-log, each planner's fitted line and exponent in its legend).

CPU per team decision is a run's training CPU seconds over its training team steps: for a
planner one team decision (N searches, one a robot) and its refits; for ``ppo-shared`` one env
step of training (labelled so).
"""

from __future__ import annotations

import json
import math
import pathlib
from typing import Any, Mapping, Sequence

import numpy as np
import pandas as pd

from eval.files import atomic_write_text
from eval.stats import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, CONFIDENCE, bootstrap_interval

SCALING_CSV, SCALING_JSON = "scaling.csv", "scaling.json"
SCALING_FIGURES = ("scaling_states_ratio.png", "scaling_success.png", "scaling_time.png")
#: the per-seed quantities of scaling.csv (columns of per_seed.csv)
QUANTITIES = ("final_reward", "episode_reward", "success", "expanded_states", "simulator_transitions",
              "cpu_per_decision", "transitions_per_decision", "states_ratio")
PLANNERS = ("qcp", "td-search", "vanilla-uct", "random-uct")
QCP, VANILLA = "qcp", "vanilla-uct"


def team_sizes(config: Mapping[str, Any]) -> dict[str, int]:
    """``{game key: team size}`` of the games that state ``team_size`` (empty: not a scaling experiment)."""
    return {g: int(spec["team_size"]) for g, spec in (config.get("games") or {}).items()
            if isinstance(spec, Mapping) and "team_size" in spec}


def is_scaling(config: Mapping[str, Any]) -> bool:
    return bool(team_sizes(config))


def scaling_table(seeds: pd.DataFrame, sizes: Mapping[str, int]) -> pd.DataFrame:
    """scaling.csv: one row per (team size, algorithm), sizes ascending."""
    rows = []
    for game, n in sorted(sizes.items(), key=lambda kv: kv[1]):
        g = seeds[seeds["game"] == game]
        for algo in dict.fromkeys(g["algo"]):
            r = g[g["algo"] == algo].sort_values("seed")
            row: dict[str, Any] = {"team_size": n, "game": game, "algo": algo, "seeds": int(r["seed"].nunique())}
            if "success_by" in r:
                row["success_by"] = next((h for h in r["success_by"].dropna() if h), "")
            for q in QUANTITIES:
                mean, lo, hi, _ = bootstrap_interval(r[q].to_numpy(dtype=float)) if q in r else (math.nan,) * 3 + (0,)
                row[f"{q}_mean"], row[f"{q}_lo"], row[f"{q}_hi"] = mean, lo, hi
            rows.append(row)
        # the paired differences Q-CP - vanilla-UCT, seed by seed
        a, b = (g[g["algo"] == x].drop_duplicates("seed").set_index("seed") for x in (QCP, VANILLA))
        both = sorted(set(a.index) & set(b.index))
        if both:
            for q, name in (("success", "success_diff"), ("final_reward", "reward_diff")):
                d = a.loc[both, q].to_numpy(dtype=float) - b.loc[both, q].to_numpy(dtype=float)
                mean, lo, hi, k = bootstrap_interval(d)
                rows.append({"team_size": n, "game": game, "algo": f"{QCP} - {VANILLA}", "seeds": k,
                             f"{name}_mean": mean, f"{name}_lo": lo, f"{name}_hi": hi})
    return pd.DataFrame(rows)


def _across(per_size: Sequence[np.ndarray], x: np.ndarray, per_game) -> tuple[float, float, float]:
    """The least-squares slope on ``x`` of ``per_game(mean over seeds)``, and its 95 % interval with
    each size's seeds resampled on their own."""
    from eval.claims import ols_slope

    if len(per_size) < 2 or any(len(v) == 0 for v in per_size):
        return math.nan, math.nan, math.nan
    point = float(ols_slope(np.array([per_game(v.mean()) for v in per_size]), x))
    if any(len(v) < 2 for v in per_size):
        return point, math.nan, math.nan
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    draws = np.stack([per_game(v[rng.integers(0, len(v), size=(BOOTSTRAP_RESAMPLES, len(v)))].mean(axis=1))
                      for v in per_size], axis=1)
    lo, hi = np.quantile(ols_slope(draws, x), [(1 - CONFIDENCE) / 2, (1 + CONFIDENCE) / 2])
    return point, float(lo), float(hi)


def _column(seeds: pd.DataFrame, game: str, algo: str, column: str) -> np.ndarray:
    r = seeds[(seeds["game"] == game) & (seeds["algo"] == algo)]
    v = r[column].to_numpy(dtype=float) if column in r else np.array([])
    return v[np.isfinite(v) & (v > 0 if column == "cpu_per_decision" else np.isfinite(v))]


def exponents(seeds: pd.DataFrame, sizes: Mapping[str, int], algos: Sequence[str]) -> dict[str, Any]:
    """Each algorithm's fitted exponent k of CPU per team decision ~ N^k (log-log slope of the
    per-size means), with its interval and the fitted prefactor."""
    out = {}
    ordered = sorted(sizes.items(), key=lambda kv: kv[1])
    for algo in algos:
        per = [(n, _column(seeds, g, algo, "cpu_per_decision")) for g, n in ordered]
        per = [(n, v) for n, v in per if len(v)]
        if len(per) < 2:
            continue
        x = np.log(np.array([n for n, _ in per], dtype=float))
        k, lo, hi = _across([v for _, v in per], x, np.log)
        means = np.array([v.mean() for _, v in per])
        intercept = float(np.mean(np.log(means)) - k * np.mean(x))
        out[algo] = {"exponent": k, "ci95": [lo, hi], "log_prefactor": intercept,
                     "sizes": [n for n, _ in per], "cpu_per_decision_mean": means.tolist(),
                     "unit": "CPU s per training team step" if algo not in PLANNERS else "CPU s per team decision"}
    return out


def states_trend(seeds: pd.DataFrame, sizes: Mapping[str, int], algo: str = QCP) -> dict[str, Any]:
    """The slope of ``algo``'s mean states ratio to vanilla-UCT per doubling of N."""
    ordered = sorted(sizes.items(), key=lambda kv: kv[1])
    per = [(n, _column(seeds, g, algo, "states_ratio")) for g, n in ordered]
    per = [(n, v) for n, v in per if len(v)]
    if len(per) < 2:
        return {}
    slope, lo, hi = _across([v for _, v in per], np.log2([n for n, _ in per]), lambda m: m)
    return {"algo": algo, "slope_per_doubling": slope, "ci95": [lo, hi], "sizes": [n for n, _ in per],
            "states_ratio_mean": [float(v.mean()) for _, v in per]}


def value_iteration_limits(config: Mapping[str, Any], sizes: Mapping[str, int]) -> list[dict[str, Any]]:
    """Per size: the states value iteration would enumerate from one start (robots on distinct
    cells, targets fixed: P(g^2, N) - 1), the (state, joint action) pairs, and whether it runs
    (``reference: optimal``) or where and why it stops (qcp_envs.optimal.MAX_TRANSITIONS)."""
    from qcp_envs.optimal import MAX_TRANSITIONS
    from qcp_envs.registration import make_model

    rows = []
    for game, n in sorted(sizes.items(), key=lambda kv: kv[1]):
        spec = config["games"][game]
        model = make_model(spec.get("env", game))
        g = int(getattr(model, "grid_size", 0))
        states = math.perm(g * g, n) - 1 if g else None
        pairs = None if states is None else states * model.n_actions ** n
        reference = spec.get("reference", config.get("reference", "optimal"))
        runs = reference == "optimal"
        why = None
        if not runs and pairs is not None:
            why = (f"{states:,} reachable states x {model.n_actions ** n:,} joint actions = {pairs:.2g} pairs from "
                   f"each start, over max_transitions={MAX_TRANSITIONS:,} (about 50 bytes a pair: "
                   f"{pairs * 50 / 2**30:,.3g} GiB), and the reference re-solves for each start")
        rows.append({"team_size": n, "game": game, "grid_size": g, "states_per_start": states,
                     "state_action_pairs": pairs, "value_iteration": "runs" if runs else "stops", "reason": why})
    return rows


def optimum_rows(seeds: pd.DataFrame, sizes: Mapping[str, int]) -> list[dict[str, Any]]:
    rows = []
    for game, n in sorted(sizes.items(), key=lambda kv: kv[1]):
        r = seeds[(seeds["game"] == game) & (seeds["algo"] == "optimal")]
        if len(r):
            rows.append({"team_size": n, "game": game,
                         "episode_reward": float(r["episode_reward"].mean()) if "episode_reward" in r else None,
                         "success": float(r["success"].mean()) if "success" in r else None, "seeds": len(r)})
    return rows


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return None if not np.isfinite(x) else round(float(x), 6)
    if isinstance(x, np.integer):
        return int(x)
    return x


#: the algorithms' colours, those of eval/report.py's figures (which imports this module, not the reverse)
COLOURS = {"qcp": "tab:red", "td-search": "tab:green", "vanilla-uct": "tab:blue", "random-uct": "tab:orange",
           "ppo-shared": "tab:olive"}


def _colour(algo: str, i: int) -> str:
    return COLOURS.get(algo, f"C{i % 10}")


def _save(fig, path: pathlib.Path) -> None:
    import io

    from eval.files import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())


def _figures(table: pd.DataFrame, record: Mapping[str, Any], folder: pathlib.Path) -> list[pathlib.Path]:
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    algos = [a for a in dict.fromkeys(table["algo"]) if " - " not in a]
    paths = []

    def errorbar(ax, r, q, algo, i, **kw):
        y = r[f"{q}_mean"].to_numpy(dtype=float)
        lo, hi = r[f"{q}_lo"].to_numpy(dtype=float), r[f"{q}_hi"].to_numpy(dtype=float)
        yerr = np.vstack([np.nan_to_num(y - lo), np.nan_to_num(hi - y)])
        ax.errorbar(r["team_size"], y, yerr=yerr, marker="o", capsize=3, color=_colour(algo, i), **kw)

    # the states ratio
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for i, algo in enumerate(algos):
        r = table[table["algo"] == algo]
        if algo in PLANNERS and algo != VANILLA and r["states_ratio_mean"].notna().any():
            errorbar(ax, r, "states_ratio", algo, i, label=algo)
    ax.axhline(1.0, color="grey", lw=0.8, ls="--", label="= vanilla-UCT")
    ax.axhline(0.75, color="grey", lw=0.8, ls=":", label="0.75 (remarkably fewer)")
    ax.set(xlabel="robots N", ylabel="states expanded / vanilla-UCT's", title="States ratio against team size")
    ax.legend(fontsize=7)
    paths.append(folder / SCALING_FIGURES[0])
    _save(fig, paths[-1])
    plt.close(fig)

    # success
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for i, algo in enumerate(algos):
        r = table[table["algo"] == algo]
        if r["success_mean"].notna().any():
            how = r["success_by"].dropna().iloc[0] if "success_by" in r and r["success_by"].notna().any() else ""
            errorbar(ax, r, "success", algo, i, label=f"{algo} ({how})" if how else algo)
    opt = record.get("optimum") or []
    if opt:
        ax.plot([o["team_size"] for o in opt], [o["success"] for o in opt], "k*", ms=10, label="exact optimum")
    ax.set(xlabel="robots N", ylabel="success rate", ylim=(-0.05, 1.05), title="Success against team size")
    ax.legend(fontsize=7)
    paths.append(folder / SCALING_FIGURES[1])
    _save(fig, paths[-1])
    plt.close(fig)

    # time per decision, log-log
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    fits = record.get("exponents") or {}
    for i, algo in enumerate(algos):
        r = table[table["algo"] == algo]
        if not r["cpu_per_decision_mean"].notna().any():
            continue
        fit = fits.get(algo)
        label = algo if algo in PLANNERS else f"{algo} (per training step)"
        if fit and fit.get("exponent") is not None:
            lo, hi = fit["ci95"]
            label += f": k = {fit['exponent']:.2f}" + (f" [{lo:.2f}, {hi:.2f}]" if lo is not None and hi is not None else "")
            ns = np.array(fit["sizes"], dtype=float)
            ax.plot(ns, np.exp(fit["log_prefactor"]) * ns ** fit["exponent"], color=_colour(algo, i), lw=0.8, ls="--")
        errorbar(ax, r, "cpu_per_decision", algo, i, label=label, ls="none")
    ax.set_xscale("log")
    ax.set_yscale("log")
    sizes = sorted(set(table["team_size"]))
    ax.set_xticks(sizes)
    ax.set_xticklabels([str(n) for n in sizes])
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # N's own ticks only
    ax.set(xlabel="robots N", ylabel="CPU s per team decision", title="Time per decision (log-log, fitted N^k)")
    ax.legend(fontsize=7)
    paths.append(folder / SCALING_FIGURES[2])
    _save(fig, paths[-1])
    plt.close(fig)
    return paths


def warm_search(specs: Sequence[Any]) -> list[str]:
    """Compile each planner's search once in this process, before a scaling sweep starts: numba
    caches it on disk, so that no worker's first planner run counts a cold compile (about a minute
    and a half, more under load) in its CPU seconds, which would bias the time exponents against
    whichever planner runs first (CoopNav-8's Q-CP in scaling.yaml). One tiny learn per planner
    algorithm on the smallest team size (the compiled search is one for every N); a second in the
    same checkout loads the cache in about a second. Returns the algorithms warmed."""
    import gymnasium as gym

    import baselines

    planners = [s for s in specs if "n_simulations" in dict(s.hyperparameters)]
    warmed = []
    for algo in dict.fromkeys(s.algo for s in planners):
        spec = min((s for s in planners if s.algo == algo), key=lambda s: gym.spec(s.env).kwargs.get("n_agents", 3))
        hyper = {**dict(spec.hyperparameters), "policy_steps": 1, "n_simulations": 2}
        env = gym.make(spec.env)
        try:
            agent = baselines.make_agent(algo, env, seed=0, **hyper)
            agent.learn(1)
        finally:
            env.close()
        warmed.append(algo)
    return warmed


def write_scaling(out: pathlib.Path, config: Mapping[str, Any]) -> dict[str, Any] | None:
    """scaling.csv, scaling.json and the three figures of a finished scaling run folder ``out``
    (from its per_seed.csv); None (nothing written) when the experiment's games state no team size."""
    sizes = team_sizes(config)
    if not sizes:
        return None
    out = pathlib.Path(out)
    seeds = pd.read_csv(out / "per_seed.csv")
    sizes = {g: n for g, n in sizes.items() if g in set(seeds["game"])}
    table = scaling_table(seeds, sizes)
    algos = [a for a in dict.fromkeys(seeds["algo"]) if a != "optimal"]
    record = {"team_sizes": {g: n for g, n in sorted(sizes.items(), key=lambda kv: kv[1])},
              "exponents": exponents(seeds, sizes, algos), "states_ratio_trend": states_trend(seeds, sizes),
              "optimum": optimum_rows(seeds, sizes), "value_iteration": value_iteration_limits(config, sizes),
              "cpu_per_decision": "training CPU seconds / training team steps (planners: a team decision, N "
                                  "searches and their refits; ppo-shared: one env step of training)"}
    record = _plain(record)
    atomic_write_text(out / SCALING_CSV, table.to_csv(index=False))
    atomic_write_text(out / SCALING_JSON, json.dumps(record, indent=2) + "\n")
    figures = _figures(table, record, out / "figures")
    return {"table": table, "record": record, "figures": figures}


def scaling_markdown(folder: pathlib.Path) -> str:
    """The "Scaling" section of results.md, from scaling.csv and scaling.json ("" when absent)."""
    folder = pathlib.Path(folder)
    if not (folder / SCALING_CSV).is_file() or not (folder / SCALING_JSON).is_file():
        return ""
    table = pd.read_csv(folder / SCALING_CSV)
    record = json.loads((folder / SCALING_JSON).read_text())

    def cell(r, q, digits=3):
        m = r.get(f"{q}_mean")
        if m is None or not np.isfinite(m):
            return "n/a"
        lo, hi = r.get(f"{q}_lo"), r.get(f"{q}_hi")
        fmt = (lambda v: f"{v:.{digits}g}") if q in ("cpu_per_decision",) else (
            lambda v: f"{v:,.0f}" if abs(v) >= 100 else f"{v:.{digits}f}")
        return fmt(m) + (f" [{fmt(lo)}, {fmt(hi)}]" if lo is not None and np.isfinite(lo) else "")

    lines = ["## Scaling", "",
             "Per team size N (CoopNav-N on the grid of the rule ceil(sqrt(16N/3))): means over seeds with 95 % "
             "bootstrap intervals. CPU per decision = training CPU seconds / training team steps (a planner's team "
             "decision: N searches and their refits; ppo-shared: one env step of training).", "",
             "| N | algorithm | final reward | success | expanded states | transitions / decision | "
             "CPU s / decision | states / vanilla-UCT's |", "|---|---|---|---|---|---|---|---|"]
    for r in table.to_dict("records"):
        if " - " in str(r["algo"]):
            continue
        lines.append(f"| {r['team_size']} | {r['algo']} | {cell(r, 'final_reward')} | {cell(r, 'success')} | "
                     f"{cell(r, 'expanded_states')} | {cell(r, 'transitions_per_decision')} | "
                     f"{cell(r, 'cpu_per_decision')} | {cell(r, 'states_ratio')} |")
    diffs = [r for r in table.to_dict("records") if " - " in str(r["algo"])]
    if diffs:
        lines += ["", "Paired Q-CP - vanilla-UCT, seed by seed:", "", "| N | success | final reward |", "|---|---|---|"]
        by_n: dict[int, dict[str, str]] = {}
        for r in diffs:
            for q, col in (("success_diff", "success"), ("reward_diff", "reward")):
                if r.get(f"{q}_mean") is not None and np.isfinite(r.get(f"{q}_mean", math.nan)):
                    by_n.setdefault(int(r["team_size"]), {})[col] = cell(r, q)
        lines += [f"| {n} | {v.get('success', 'n/a')} | {v.get('reward', 'n/a')} |" for n, v in sorted(by_n.items())]
    fits = record.get("exponents") or {}
    if fits:
        lines += ["", "Fitted exponents k of CPU per team decision ~ N^k (log-log least squares over the sizes' "
                  "means; sizes resampled independently): " + "; ".join(
                      f"{a} {f['exponent']:.2f}" + (f" [{f['ci95'][0]:.2f}, {f['ci95'][1]:.2f}]"
                                                    if f["ci95"][0] is not None else "")
                      for a, f in fits.items() if f.get("exponent") is not None) + "."]
    trend = record.get("states_ratio_trend") or {}
    if trend.get("slope_per_doubling") is not None:
        lo, hi = trend["ci95"]
        lines += ["", f"Q-CP's states ratio changes by {trend['slope_per_doubling']:+.3f} per doubling of N"
                  + (f" [{lo:+.3f}, {hi:+.3f}]." if lo is not None else ".")]
    vi = record.get("value_iteration") or []
    if vi:
        lines += ["", "Exact optimum (value iteration): " + "; ".join(
            f"N = {v['team_size']}: {v['value_iteration']}" + (f" ({v['reason']})" if v.get("reason") else "")
            for v in vi) + "."]
    lines += ["", *[f"![{name[:-4]}](figures/{name})" for name in SCALING_FIGURES if (folder / "figures" / name).is_file()]]
    return "\n".join(lines) + "\n"


__all__ = ["write_scaling", "warm_search", "scaling_markdown", "scaling_table", "exponents", "states_trend", "value_iteration_limits",
           "team_sizes", "is_scaling", "SCALING_CSV", "SCALING_JSON", "SCALING_FIGURES"]
