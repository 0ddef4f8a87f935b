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
