"""The scaling experiment (eval/experiments/scaling.yaml, eval/scaling.py): the file loads and is
checked (its seeds apart from the paper's, each game's team size its game's), its claims parse,
scaling.csv / scaling.json / the three figures from a run folder, and (slow) the --quick run end to end."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

import baselines
from eval.configs import ConfigError, check_experiment, load_experiment, seed_sets

from helpers import run_python


def test_the_scaling_file_loads_and_is_checked():
    from eval.claims import claims_from_config

    config = load_experiment("scaling")
    check_experiment(config, baselines.algorithm_names())
    quick = load_experiment("scaling", quick=True)
    check_experiment(quick, baselines.algorithm_names())
    played = set(seed_sets(quick)["tuning"]) | set(seed_sets(quick)["evaluation"])
    assert played <= set(seed_sets(config)["tuning"])  # --quick never plays an evaluation seed
    assert [g["team_size"] for g in config["games"].values()] == [8, 6, 4, 3, 2]  # the largest first
    assert config["algorithms"] == ["qcp", "td-search", "vanilla-uct", "random-uct", "ppo-shared"]
    sets, paper = seed_sets(config), seed_sets(load_experiment("paper"))
    assert len(sets["evaluation"]) >= 10  # the floor, at every size
    mine = set(sets["tuning"]) | set(sets["evaluation"])
    assert not mine & (set(paper["tuning"]) | set(paper["evaluation"]))  # apart from the paper's seeds
    claims = {c.id: c for c in claims_from_config(config)}
    assert len(claims) == 7 and claims["scaling-states-ratio-does-not-grow"].across is not None
    assert claims["scaling-qcp-beats-shared-ppo-at-8"].games == ("coopnav8",)
    # the exact optimum where value iteration fits, a stated none beyond
    assert {k: g["reference"] for k, g in config["games"].items()} == {
        "coopnav8": "none", "coopnav6": "none", "coopnav4": "none", "coopnav3": "optimal", "coopnav2": "optimal"}


def test_a_team_size_that_is_not_the_game_s_is_refused():
    config = load_experiment("scaling")
    config["games"]["coopnav6"]["team_size"] = 5
    with pytest.raises(ConfigError, match="team_size is 5, but its game 'qcp/CoopNav-6-v0' has 6 robots"):
        check_experiment(config)
    config = load_experiment("scaling")
    config["claims"][0]["kind"] = "magic"
    check_experiment(config)  # the claims are eval.claims' to check
    from eval.claims import check_claims_config

    with pytest.raises(ConfigError, match="kind 'magic'"):
        check_claims_config(config)


def _per_seed(tmp_path, sizes=(2, 3, 4)):
    """A run folder's per_seed.csv: four planners, ppo-shared and (N <= 3) the optimum's row."""
    rng = np.random.default_rng(0)
    rows = []
    for n in sizes:
        for algo, k in (("qcp", 1.5), ("vanilla-uct", 2.0), ("td-search", 1.5), ("random-uct", 1.5), ("ppo-shared", 1.0)):
            for seed in range(400, 404):
                cpu = 1e-3 * n ** k * rng.uniform(0.97, 1.03)
                planner = algo != "ppo-shared"
                rows.append(dict(game=f"coopnav{n}", algo=algo, seed=seed, final_reward=0.5, episode_reward=0.4,
                                 success=0.8 - 0.05 * n, success_by="plan" if planner else "predict",
                                 expanded_states=1000.0 * n if planner else np.nan, distinct_states=1000.0,
                                 cpu_seconds=cpu * 245, simulator_transitions=5e4 * n, timesteps=245,
                                 cpu_per_decision=cpu, transitions_per_decision=5e4 * n / 245,
                                 states_ratio=(0.6 if algo == "qcp" else 1.0) if planner else np.nan))
        if n <= 3:
            rows.append(dict(game=f"coopnav{n}", algo="optimal", seed=400, final_reward=np.nan, episode_reward=0.7,
                             success=0.9, success_by="plan"))
    pd.DataFrame(rows).to_csv(tmp_path / "per_seed.csv", index=False)
    games = {f"coopnav{n}": {"env": f"qcp/CoopNav-{n}-v0", "team_size": n, "iterations": 3,
                             "reference": "optimal" if n <= 3 else "none"} for n in sizes}
    return {"games": games, "algorithms": ["qcp", "vanilla-uct"]}


def test_write_scaling_writes_the_table_the_record_and_the_figures(tmp_path):
    from eval.scaling import SCALING_FIGURES, scaling_markdown, write_scaling

    config = _per_seed(tmp_path)
    assert write_scaling(tmp_path, {"games": {"door": {"env": "qcp/DoorPassing-v1"}}}) is None  # not a scaling run
    write_scaling(tmp_path, config)
    table = pd.read_csv(tmp_path / "scaling.csv")
    assert list(table["team_size"].drop_duplicates()) == [2, 3, 4]
    q = table[(table["algo"] == "qcp") & (table["team_size"] == 4)].iloc[0]
    assert q["states_ratio_mean"] == pytest.approx(0.6) and q["seeds"] == 4
    assert q["cpu_per_decision_lo"] <= q["cpu_per_decision_mean"] <= q["cpu_per_decision_hi"]
    diff = table[table["algo"] == "qcp - vanilla-uct"]
    assert len(diff) == 6 and diff["success_diff_mean"].dropna().abs().max() == pytest.approx(0.0)
    record = json.loads((tmp_path / "scaling.json").read_text())
    assert record["exponents"]["qcp"]["exponent"] == pytest.approx(1.5, abs=0.05)
    assert record["exponents"]["vanilla-uct"]["exponent"] == pytest.approx(2.0, abs=0.05)
    lo, hi = record["exponents"]["qcp"]["ci95"]
    assert lo <= 1.5 <= hi
    assert record["states_ratio_trend"]["slope_per_doubling"] == pytest.approx(0.0, abs=1e-6)
    assert [o["team_size"] for o in record["optimum"]] == [2, 3]
    vi = {v["team_size"]: v for v in record["value_iteration"]}
    assert vi[3]["states_per_start"] == 3359 and vi[3]["value_iteration"] == "runs"
    assert vi[4]["value_iteration"] == "stops" and vi[4]["states_per_start"] == 303_599
    assert "max_transitions" in vi[4]["reason"]
    for name in SCALING_FIGURES:
        assert (tmp_path / "figures" / name).stat().st_size > 1000
    text = scaling_markdown(tmp_path)
    assert text.startswith("## Scaling") and "Fitted exponents" in text and "N = 4: stops" in text


@pytest.mark.slow
def test_the_quick_scaling_run_end_to_end(tmp_path):
    """python -m eval paper --config scaling --quick: 5 sizes x 5 algorithms x 2 seeds, then its
    scaling outputs and the experiment's own claims (not the paper's)."""
    out = tmp_path / "q"
    run_python(["-m", "eval", "paper", "--config", "scaling", "--quick", "--out", str(out), "--workers", "1",
                "--no-tensorboard", "--no-progress"], timeout=1800)
    table = pd.read_csv(out / "scaling.csv")
    assert set(table["team_size"]) == {2, 3, 4, 6, 8}
    assert {"qcp", "vanilla-uct", "ppo-shared", "optimal"} <= set(table["algo"])
    record = json.loads((out / "scaling.json").read_text())
    assert set(record["exponents"]) >= {"qcp", "vanilla-uct", "td-search", "random-uct"}
    for name in ("scaling_states_ratio.png", "scaling_success.png", "scaling_time.png"):
        assert (out / "figures" / name).is_file()
    claims = json.loads((out / "claims.json").read_text())
    assert [c["id"] for c in claims][0] == "scaling-qcp-fewer-states-every-n" and len(claims) == 7
    assert "## The experiment's claims" in (out / "claims.md").read_text()
    assert "## Scaling" in (out / "results.md").read_text()
