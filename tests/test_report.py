"""The statistics of the tables (against scipy, and inside each metric's range) and the figures
(colours, ticks, smoothing read back from the matplotlib artists)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pytest  # noqa: E402
from matplotlib.colors import rgb_to_hsv, to_rgb  # noqa: E402
from scipy import stats  # noqa: E402

from eval.claims import check_claims  # noqa: E402
from eval.report import (bootstrap_interval, iqm, markdown_table, per_run, plot_reward, plot_reward_vs,  # noqa: E402
                         plot_states, smoothed, success_interval, summary_table, wilson_interval)


ALGOS = ["qcp", "vanilla-uct", "random-uct"]


def synthetic_frame(iterations=12, seeds=3) -> pd.DataFrame:
    """Metrics as the sweep writes them: per game, algorithm, seed and iteration."""
    rng = np.random.default_rng(0)
    rows = []
    for a, algo in enumerate(ALGOS):
        for seed in range(seeds):
            explored = 0
            for it in range(1, iterations + 1):
                new = int(rng.integers(50, 300) * (a + 1) * (3 if it == 1 else 1))
                explored += new
                rows.append(dict(game="coopnav", env="qcp/CoopNav-3-v0", algo=algo, seed=seed, iteration=it,
                                 normalized_reward=float(np.clip(0.2 + 0.03 * it + rng.normal(0, 0.05), 0, 1)),
                                 expanded_states=explored, new_expanded_states=new, distinct_states=explored // 2,
                                 new_distinct_states=new // 2, simulator_transitions=100 * it, cpu_seconds=0.05 * it,
                                 iteration_time=0.1, eval_success_rate=[0.9, 1.0, 0.7][seed], eval_episodes=10))
    return pd.DataFrame(rows)


# ---------------------------------------------------------------- statistics
def test_iqm_is_scipys_trimmed_mean():
    rng = np.random.default_rng(1)
    for n in range(1, 13):
        x = rng.random(n)
        assert iqm(x) == pytest.approx(stats.trim_mean(x, 0.25))
    assert np.isnan(iqm([]))


def test_wilson_is_scipys_wilson_interval():
    for k, n in [(0, 5), (3, 10), (9, 10), (20, 20), (37, 100)]:
        expected = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        est = wilson_interval(k, n)
        assert est.mean == k / n and est.n == n
        assert (est.lo, est.hi) == pytest.approx((expected.low, expected.high), abs=1e-12)


@pytest.mark.parametrize("values, low, high", [([0.9, 1.0], 0, 1), ([0.9, 1.0, 1.0, 0.8], 0, 1),
                                               ([3, 0, 0], 0, np.inf), ([120, 4000, 80, 95, 101], 0, np.inf)])
def test_bootstrap_interval_stays_in_the_metric_range(values, low, high):
    for statistic in ("mean", "iqm"):
        est = bootstrap_interval(values, statistic)
        assert low <= min(values) <= est.lo <= est.mean <= est.hi <= max(values) <= high
        assert bootstrap_interval(values, statistic) == est  # fixed seed: the same table every time
    # the Student-t interval these replace left the range on the same data
    x = np.asarray(values, dtype=float)
    half = stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x))
    assert x.mean() - half < low or x.mean() + half > high or len(x) > 4


def test_bootstrap_edge_cases():
    one = bootstrap_interval([0.4])
    assert one.mean == 0.4 and np.isnan(one.lo) and one.n == 1
    assert bootstrap_interval([]).n == 0 and np.isnan(bootstrap_interval([np.nan]).mean)
    with pytest.raises(ValueError, match="'mean' or 'iqm'"):
        bootstrap_interval([1, 2], "median")


def test_success_rate_takes_the_seed_as_the_unit():
    # a seed's episodes share its learned values: a bimodal algorithm (always / never) gets the
    # interval of its seeds, not of 30 independent episodes
    est = success_interval([1.0, 0.0, 1.0], [10, 10, 10])
    assert est == bootstrap_interval([1.0, 0.0, 1.0]) and est.n == 3
    assert est.lo == 0.0 and est.hi == 1.0
    # one seed: the Wilson interval over its episodes is the only spread there is
    one = success_interval([0.9], [10])
    assert one.mean == pytest.approx(0.9) and one.n == 10
    assert (one.lo, one.hi) == pytest.approx(tuple(stats.binomtest(9, 10).proportion_ci(method="wilson")))


def test_summary_table_and_markdown():
    runs = per_run(synthetic_frame(), final_iterations=3)
    summary = summary_table(runs, ALGOS)
    for m in ("final_reward", "expanded_states", "distinct_states", "simulator_transitions", "cpu_seconds", "wall_time",
              "eval_success_rate"):
        assert (summary[f"{m}_lo"] <= summary[f"{m}_mean"]).all() and (summary[f"{m}_mean"] <= summary[f"{m}_hi"]).all()
        assert summary[f"{m}_iqm"].notna().all()
    assert summary["eval_success_rate_hi"].max() <= 1 and (summary["eval_success_rate_episodes"] == 3).all()
    table = markdown_table(summary, {"coopnav": "CoopNav-3"})
    header = table.splitlines()[0]
    assert header.count("IQM") == 2 and "success by predict (greedy policy)" in header
    row = table.splitlines()[2].split("|")
    assert "[" in row[4] and "[" not in row[5]  # mean [lo, hi], then the IQM
    results = check_claims(synthetic_frame(), runs, 3)
    assert all(r["tests"] or r["verdict"] == "NOT EVALUATED" for r in results)


def test_reference_rows_close_each_game_with_every_fraction(tmp_path):
    """The reference row (optimal) joins the table after the algorithms, with each algorithm's
    episode reward as a fraction of the reference's; write_report keeps it in results.md."""
    from eval.report import write_report

    frame = synthetic_frame().assign(eval_reward=0.3)
    reference = pd.DataFrame([dict(game="coopnav", env="qcp/CoopNav-3-v0", algo="optimal", seed=s, final_reward=0.6,
                                   plan_success_rate=1.0, plan_episodes=5, plan_reward=0.6, episode_reward=0.6,
                                   reference="exact optimum (value iteration)", reference_hash="x") for s in range(3)])
    rep = write_report(frame, tmp_path, algo_order=ALGOS, labels={"coopnav": "CoopNav-3"}, final_iterations=3,
                       reference=reference)
    lines = rep["table"].splitlines()
    header = [c.strip() for c in lines[0].split("|")]
    assert "/ reference" in header and "episode reward" in header
    rows = [[c.strip() for c in line.split("|")] for line in lines[2:]]
    assert [r[2] for r in rows] == [*ALGOS, "optimal"]
    col = header.index("/ reference")
    assert [r[col] for r in rows] == ["0.50", "0.50", "0.50", "1.00"]
    assert rows[-1][header.index("expanded states (planners)")] == "n/a"
    assert "exact optimum (value iteration)" in (tmp_path / "results.md").read_text()


# ---------------------------------------------------------------- figures
def bar_colours(ax):
    return [tuple(np.round(p.get_facecolor()[:3], 3)) for p in ax.patches]


def test_states_figure_colours_every_bar_by_algorithm():
    g = synthetic_frame(iterations=3)
    fig, ax = plt.subplots()
    plot_states(ax, g, ALGOS)
    colours = bar_colours(ax)
    per_algo = len(colours) // len(ALGOS)  # 3 base bars then 3 tops, per algorithm
    grey = tuple(np.round(to_rgb("0.65"), 3))
    tops = [set(colours[i * per_algo + 3: (i + 1) * per_algo]) for i in range(len(ALGOS))]
    assert all(len(t) == 1 for t in tops) and len(set.union(*tops)) == len(ALGOS), "one light top colour per algorithm"
    assert grey not in set(colours)
    # iteration 1: every state is new, so its bar is all top: a light tint of the algorithm's own hue
    for i in range(len(ALGOS)):
        base, top = (rgb_to_hsv(np.array(colours[i * per_algo + k])) for k in (0, 3))
        assert abs(base[0] - top[0]) < 0.02 and top[1] < base[1] and top[2] >= base[2]
    plt.close(fig)


def visible_major_ticks(ax):
    lo, hi = ax.get_xlim()
    return [t for t in ax.get_xticks() if lo <= t <= hi]


@pytest.mark.parametrize("scale", [1, 100])  # a narrow and a wide range of expanded states
def test_reward_vs_states_axis_has_several_ticks(scale):
    g = synthetic_frame()
    if scale == 1:
        g = g.assign(expanded_states=2000 + g["iteration"] * 40)
    else:
        g = g.assign(expanded_states=g["expanded_states"] * g["algo"].map({"qcp": 1, "vanilla-uct": 10, "random-uct": 100}))
    fig, ax = plt.subplots()
    plot_reward_vs(ax, g, ALGOS, "expanded_states")
    fig.canvas.draw()
    assert len(visible_major_ticks(ax)) >= 3
    labels = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
    assert len(labels) >= 3
    plt.close(fig)


def test_reward_curves_can_be_smoothed():
    g = synthetic_frame()
    fig, ax = plt.subplots()
    plot_reward(ax, g, ["qcp"], smooth=5)
    line = ax.get_lines()[0].get_ydata()
    q = g[g["algo"] == "qcp"].copy()
    q["r"] = q.groupby("seed")["normalized_reward"].transform(lambda x: x.rolling(5, min_periods=1).mean())
    np.testing.assert_allclose(line, q.groupby("iteration")["r"].mean().to_numpy())
    raw = q.groupby("iteration")["normalized_reward"].mean().to_numpy()
    assert np.abs(np.diff(line)).sum() < np.abs(np.diff(raw)).sum()  # smoother
    assert smoothed(g, "normalized_reward", 1).equals(g["normalized_reward"])
    with pytest.raises(ValueError, match="smooth"):
        smoothed(g, "normalized_reward", 0)
    plt.close(fig)



# ---------------------------------------------------------------- the leaderboard
def _table_rows(text: str, heading: str) -> list[list[str]]:
    """The rows (header first, the separator dropped) of the first table after ``heading``."""
    lines = text.split(heading, 1)[1].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    table = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        table.append([c.strip() for c in line.strip().strip("|").split("|")])
    return [table[0], *table[2:]]


def test_the_leaderboard_ranks_the_rows_in_short_tables_with_results_md_s_numbers(tmp_path):
    """leaderboard_markdown on a small run folder: the across-games IQM strings are results.md's,
    the rows are ranked (the reference row first in its game), every table has at most 5 columns,
    it names the env ids the run ran and links the full pages."""
    from eval.report import LEADERBOARD_COLUMNS, leaderboard_markdown, write_report

    rng = np.random.default_rng(1)
    frame = synthetic_frame()
    frame["eval_reward"] = frame["algo"].map({"qcp": 0.5, "vanilla-uct": 0.45, "random-uct": 0.3}) \
        + rng.normal(0, 0.02, len(frame))
    reference = pd.DataFrame([dict(game="coopnav", env="qcp/CoopNav-3-v0", algo="optimal", seed=s, final_reward=0.6,
                                   plan_success_rate=1.0, plan_episodes=5, plan_reward=0.6, episode_reward=0.6,
                                   reference="exact optimum (value iteration)", reference_hash="x") for s in range(3)])
    runs = per_run(frame, 3)
    claims = check_claims(frame, runs, 3)
    write_report(frame, tmp_path, algo_order=ALGOS, labels={"coopnav": "CoopNav-3"}, final_iterations=3,
                 reference=reference, claims=claims)
    text = leaderboard_markdown(tmp_path, results_link="../r/results.md", claims_link="../r/claims.md")
    results_md = (tmp_path / "results.md").read_text()

    tables = [line for line in text.splitlines() if line.startswith("|---")]
    assert len(tables) >= 3 and all(line.count("|") - 1 <= LEADERBOARD_COLUMNS for line in tables)
    across = _table_rows(text, "## Across games")
    assert across[0][:3] == ["rank", "algorithm", "IQM [95 %]"]
    full = {r[0]: r for r in _table_rows(results_md, "## Across games")[1:]}
    iqm_col = _table_rows(results_md, "## Across games")[0].index("IQM")
    for rank, algo, iqm_text, *_ in across[1:]:
        assert iqm_text == full[algo][iqm_col], algo
    assert [r[0] for r in across[1:]] == [str(i) for i in range(1, len(across))]
    iqms = [float(r[2].split()[0]) for r in across[1:]]
    assert iqms == sorted(iqms, reverse=True) and across[1][1] == "qcp"

    game = _table_rows(text, "### CoopNav-3")
    assert game[0] == ["rank", "algorithm", "episode reward [95 %]", "/ reference", "success"]
    assert game[1][:2] == ["ref", "optimal"] and game[1][3] == "1.00"
    rewards = [float(r[2].split()[0]) for r in game[2:]]
    assert rewards == sorted(rewards, reverse=True) and {r[1] for r in game[2:]} == set(ALGOS)

    verdicts = _table_rows(text, "## The paper's claims")
    assert verdicts[0] == ["game", "claim", "verdict"] and len(verdicts) > 1
    assert "`qcp/CoopNav-3-v0`" in text or "env ids it ran: not recorded" in text
    assert "](../r/results.md)" in text and "](../r/claims.md)" in text
