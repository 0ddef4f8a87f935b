"""The claims' paired statistics and three-way verdicts, on frames whose answer is known by
construction: the pairing over seeds, each verdict at and around its threshold, the conjunction
of a claim's tests, and seeds that only some algorithms ran."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from eval.claims import (HELD, INCONCLUSIVE, NOT_EVALUATED, NOT_HELD, check_claims, claims_markdown,
                         combine_verdicts, one_sided_verdict, paired_bootstrap)
from eval.report import bootstrap_interval, per_run

DOOR = "qcp/DoorPassing-v1"


def test_the_pairing_removes_what_the_seeds_share():
    # B varies a lot from seed to seed, A is B plus a small, steady gain: unpaired, the two
    # intervals overlap; paired, the difference's interval clears zero
    rng = np.random.default_rng(1)
    b = rng.uniform(0.2, 0.8, 20)
    a = b + 0.03 + rng.normal(0, 0.005, 20)
    ia, ib = bootstrap_interval(a), bootstrap_interval(b)
    assert ia.lo < ib.hi  # the unpaired intervals overlap
    point, lo, hi, n = paired_bootstrap({"a": a, "b": b}, lambda m: m["a"] - m["b"])
    assert n == 20 and point == pytest.approx(0.03, abs=0.005) and 0 < lo <= point <= hi
    # fixed resampling seed: the same numbers give the same interval
    assert paired_bootstrap({"a": a, "b": b}, lambda m: m["a"] - m["b"]) == (point, lo, hi, n)


def test_paired_bootstrap_edge_cases():
    point, lo, hi, n = paired_bootstrap({"x": np.array([0.4])}, lambda m: m["x"])
    assert (point, n) == (0.4, 1) and np.isnan(lo) and np.isnan(hi)
    assert paired_bootstrap({"x": np.array([])}, lambda m: m["x"])[3] == 0
    with pytest.raises(ValueError, match="one value per seed"):
        paired_bootstrap({"x": np.ones(3), "y": np.ones(4)}, lambda m: m["x"])
    # per-seed vectors: the statistic sees the mean over seeds of each component
    per_iteration = np.array([[0.2, 0.6], [0.4, 0.2]])
    assert paired_bootstrap({"r": per_iteration}, lambda m: np.max(m["r"], axis=-1))[0] == pytest.approx(0.4)


@pytest.mark.parametrize("lo, hi, side, threshold, verdict", [
    (0.30, 0.40, "<=", 0.45, HELD), (0.50, 0.60, "<=", 0.45, NOT_HELD), (0.40, 0.50, "<=", 0.45, INCONCLUSIVE),
    (0.30, 0.45, "<=", 0.45, HELD), (0.30, 0.45, "<", 0.45, INCONCLUSIVE), (0.45, 0.50, "<", 0.45, NOT_HELD),
    (0.10, 0.20, ">", 0.0, HELD), (-0.2, -0.1, ">", 0.0, NOT_HELD), (0.0, 0.0, ">", 0.0, NOT_HELD),
    (-0.05, 0.1, ">=", -0.10, HELD), (float("nan"), float("nan"), "<=", 1.0, INCONCLUSIVE),
])
def test_one_sided_verdict(lo, hi, side, threshold, verdict):
    assert one_sided_verdict(lo, hi, side, threshold) == verdict


def test_a_claim_of_several_tests_is_their_conjunction():
    assert combine_verdicts([HELD, HELD]) == HELD
    assert combine_verdicts([HELD, INCONCLUSIVE]) == INCONCLUSIVE
    assert combine_verdicts([INCONCLUSIVE, NOT_HELD, HELD]) == NOT_HELD


def door_frame(qcp_success, td_success, qcp_ratio, seeds=10, iterations=8) -> pd.DataFrame:
    """Door runs of Q-CP, vanilla-UCT and TD-search, with per-seed success rates and Q-CP's states
    expanded per iteration a given fraction of vanilla-UCT's (seed-varying counts)."""
    rows = []
    for algo in ("qcp", "vanilla-uct", "td-search"):
        for seed in range(seeds):
            explored = 0
            for it in range(1, iterations + 1):
                base = 1000 + 100 * seed + 10 * it
                new = {"qcp": qcp_ratio[seed] * base, "vanilla-uct": base, "td-search": 0.8 * base}[algo]
                explored += new
                success = {"qcp": qcp_success[seed], "td-search": td_success[seed], "vanilla-uct": 1.0}[algo]
                rows.append(dict(game="door", env=DOOR, algo=algo, seed=100 + seed, iteration=it,
                                 normalized_reward=0.2, expanded_states=explored, new_expanded_states=new,
                                 distinct_states=explored, new_distinct_states=new, simulator_transitions=10 * it,
                                 cpu_seconds=0.1 * it, iteration_time=0.1,
                                 plan_success_rate=success, plan_episodes=5))
    return pd.DataFrame(rows)


def door_verdicts(frame: pd.DataFrame) -> dict[str, dict]:
    return {c["id"]: c for c in check_claims(frame, per_run(frame, 5), 5) if c["env"] == DOOR}


def test_door_verdicts_follow_the_per_seed_numbers():
    never, always = [0.0] * 10, [1.0] * 10
    held = door_verdicts(door_frame(always, never, [0.40] * 10))
    assert held["door-td-fails"]["verdict"] == HELD and held["door-qcp-60pct-fewer-states"]["verdict"] == HELD
    ratio = held["door-qcp-60pct-fewer-states"]["tests"][0]
    assert ratio["estimate"] == pytest.approx(0.40) and ratio["seeds"] == 10
    # TD-search passes in 0.4 or 0.8 of each seed's episodes: the first test fails, so the claim does
    half = door_verdicts(door_frame(always, [0.4, 0.8] * 5, [0.50] * 10))
    assert [t["verdict"] for t in half["door-td-fails"]["tests"]] == [NOT_HELD, HELD]
    assert half["door-td-fails"]["verdict"] == NOT_HELD
    assert half["door-qcp-60pct-fewer-states"]["verdict"] == NOT_HELD
    # a bimodal ratio around the threshold: the interval straddles it
    mixed = door_verdicts(door_frame(always, never, [0.30, 0.60] * 5))
    assert mixed["door-qcp-60pct-fewer-states"]["verdict"] == INCONCLUSIVE


def test_claims_pair_only_the_seeds_every_algorithm_ran_and_ignore_row_order():
    frame = door_frame([1.0] * 10, [0.0] * 10, [0.40] * 10)
    partial = frame[~((frame["algo"] == "td-search") & (frame["seed"] >= 106))]  # TD-search ran 6 seeds
    verdicts = door_verdicts(partial)
    assert verdicts["door-td-fails"]["seeds"] == 6 and verdicts["door-qcp-60pct-fewer-states"]["seeds"] == 10
    shuffled = door_verdicts(partial.sample(frac=1.0, random_state=3))
    assert shuffled == verdicts


def test_claims_without_their_algorithms_are_not_evaluated_and_print_as_a_table():
    frame = door_frame([1.0] * 4, [0.0] * 4, [0.4] * 4, seeds=4)
    frame = frame[frame["algo"] != "td-search"]
    results = check_claims(frame, per_run(frame, 5), 5)
    by_id = {c["id"]: c for c in results}
    assert by_id["door-td-fails"]["verdict"] == NOT_EVALUATED
    assert by_id["coopnav-qcp-fewer-states-than-vanilla"]["verdict"] == NOT_EVALUATED
    text = claims_markdown(results, header="**Tuning seeds** 100-103")
    assert text.splitlines()[0] == "**Tuning seeds** 100-103"
    assert "NOT EVALUATED" in text and "0.400 [0.400, 0.400] (HELD: <= 0.450)" in text


# ---------------------------------------------------------------------- an experiment file's own claims
def scaling_frame(ratio_of_n, cpu_qcp_of_n, cpu_vanilla_of_n, sizes=(2, 4, 8), seeds=8, iterations=4,
                  rng_seed=0) -> pd.DataFrame:
    """Runs of Q-CP and vanilla-UCT at team sizes ``sizes``: Q-CP's states ratio ``ratio_of_n(N)``
    and each algorithm's CPU seconds per team step ``cpu_*_of_n(N)``, with seed-to-seed noise."""
    rng = np.random.default_rng(rng_seed)
    rows = []
    for n in sizes:
        for seed in range(seeds):
            for algo in ("qcp", "vanilla-uct"):
                cpu = (cpu_qcp_of_n if algo == "qcp" else cpu_vanilla_of_n)(n) * rng.uniform(0.95, 1.05)
                ratio = ratio_of_n(n) + rng.normal(0, 0.01) if algo == "qcp" else 1.0
                steps, explored = 20, 0
                for it in range(1, iterations + 1):
                    new = ratio * (1000 + 50 * seed + 10 * it)
                    explored += new
                    rows.append(dict(game=f"coopnav{n}", env=f"qcp/CoopNav-{n}-v0", algo=algo, seed=400 + seed,
                                     iteration=it, normalized_reward=0.5 + 0.01 * (algo == "qcp"),
                                     expanded_states=explored, new_expanded_states=new, distinct_states=explored,
                                     simulator_transitions=100 * it, cpu_seconds=cpu * 5 * it, iteration_time=0.1,
                                     timesteps_budget=steps, plan_success_rate=0.8, plan_episodes=5))
    return pd.DataFrame(rows)


def scaling_config(claims, sizes=(2, 4, 8)) -> dict:
    return {"games": {f"coopnav{n}": {"env": f"qcp/CoopNav-{n}-v0", "team_size": n, "iterations": 4} for n in sizes},
            "algorithms": ["qcp", "vanilla-uct"], "claims": claims}


TREND = {"id": "trend", "claim": "the ratio does not grow", "kind": "trend", "a": "qcp", "b": "vanilla-uct",
         "of": {"kind": "states_ratio"}, "side": "<=", "threshold": 0.05}
EXPONENT = {"id": "exp", "claim": "Q-CP's time grows no faster", "kind": "exponent", "a": "qcp", "b": "vanilla-uct",
            "side": "<=", "threshold": 0.0}
EVERY_N = {"id": "every", "claim": "fewer states at every N", "kind": "states_ratio", "a": "qcp", "b": "vanilla-uct",
           "side": "<=", "threshold": 0.75}


def _decide(frame, claims):
    from eval.claims import check_claims as decide

    return {r["id"]: r for r in decide(frame, per_run(frame, 2), 2, scaling_config(claims))}


@pytest.mark.parametrize("slope, verdict", [(0.0, HELD), (0.02, HELD), (0.15, NOT_HELD)])
def test_a_trend_claim_fits_the_slope_per_doubling(slope, verdict):
    # ratio = 0.5 + slope * log2 N: a known slope per doubling of N
    frame = scaling_frame(lambda n: 0.5 + slope * np.log2(n), lambda n: 0.01 * n, lambda n: 0.01 * n)
    r = _decide(frame, [TREND])["trend"]
    t = r["tests"][0]
    assert t["estimate"] == pytest.approx(slope, abs=0.01) and r["verdict"] == verdict
    assert t["x"] == pytest.approx([1.0, 2.0, 3.0]) and len(t["per_game"]) == 3  # log2 N


@pytest.mark.parametrize("k_qcp, k_vanilla, verdict", [(1.5, 2.5, HELD), (2.0, 2.0, INCONCLUSIVE), (3.0, 2.0, NOT_HELD)])
def test_an_exponent_claim_compares_log_log_slopes(k_qcp, k_vanilla, verdict):
    frame = scaling_frame(lambda n: 0.5, lambda n: 1e-3 * n ** k_qcp, lambda n: 2e-3 * n ** k_vanilla)
    t = _decide(frame, [EXPONENT])["exp"]["tests"][0]
    assert t["estimate"] == pytest.approx(k_qcp - k_vanilla, abs=0.05)
    assert t["verdict"] == verdict
    alone = _decide(frame, [{**EXPONENT, "b": None, "id": "exp", "threshold": 10}])["exp"]["tests"][0]
    assert alone["estimate"] == pytest.approx(k_qcp, abs=0.05)  # b left out: a's own exponent


def test_a_claim_over_several_games_is_one_test_a_game():
    good = scaling_frame(lambda n: 0.5, lambda n: 0.01, lambda n: 0.01)
    r = _decide(good, [EVERY_N])["every"]
    assert r["verdict"] == HELD and [t["game"] for t in r["tests"]] == ["coopnav2", "coopnav4", "coopnav8"]
    bad_at_8 = scaling_frame(lambda n: 0.5 if n < 8 else 0.95, lambda n: 0.01, lambda n: 0.01)
    r = _decide(bad_at_8, [EVERY_N])["every"]
    assert r["verdict"] == NOT_HELD and [t["verdict"] for t in r["tests"]] == [HELD, HELD, NOT_HELD]
    assert "coopnav8: " in claims_markdown([r], title="The experiment's claims")
    missing = _decide(good[good["game"] != "coopnav4"], [EVERY_N])["every"]
    assert missing["verdict"] == NOT_EVALUATED and "coopnav4" in missing["reason"]


def test_a_config_s_claims_replace_the_paper_s():
    # the paper's CoopNav-3 claims are not decided on a scaling run, even when it has CoopNav-3
    frame = scaling_frame(lambda n: 0.5, lambda n: 0.01, lambda n: 0.01, sizes=(2, 3))
    frame["env"] = frame["env"].where(frame["game"] != "coopnav3", "qcp/CoopNav-3-v0")
    results = check_claims(frame, per_run(frame, 2), 2, scaling_config([EVERY_N], sizes=(2, 3)))
    assert [r["id"] for r in results] == ["every"]
    assert any(r["env"] == "qcp/CoopNav-3-v0" for r in check_claims(frame, per_run(frame, 2), 2))  # without: the paper's


@pytest.mark.parametrize("bad, message", [
    ({**EVERY_N, "kind": "magic"}, "kind 'magic'"),
    ({**EVERY_N, "side": "=="}, "side must be"),
    ({**EVERY_N, "threshold": "high"}, "threshold must be a number"),
    ({**EVERY_N, "games": ["coopnav99"]}, "games must be"),
    ({**EVERY_N, "colour": 1}, "unknown keys"),
    ({k: v for k, v in EVERY_N.items() if k != "b"}, "needs b"),
    ({**TREND, "of": None}, "needs of"),
    ({**TREND, "games": ["coopnav2"]}, "at least two games"),
])
def test_a_config_s_claims_are_checked(bad, message):
    from eval.claims import claims_from_config

    with pytest.raises(ValueError, match=message):
        claims_from_config(scaling_config([bad]))
    with pytest.raises(ValueError, match="unique"):
        claims_from_config(scaling_config([EVERY_N, EVERY_N]))
