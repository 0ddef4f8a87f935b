"""Across-game aggregates (eval/aggregate.py): rliable's definitions on rliable's own kind of
inputs, the stratified bootstrap's intervals, and the normalised scores of a per-seed table."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from eval import aggregate as agg

rliable_metrics = pytest.importorskip("rliable.metrics")


@pytest.fixture
def scores():
    rng = np.random.default_rng(3)
    return {"x": rng.normal(0.6, 0.2, (10, 5)), "y": rng.normal(0.5, 0.3, (10, 5)), "ties": np.round(rng.random((10, 5)), 1)}


def test_the_point_estimates_are_rliable_s(scores):
    for s in scores.values():
        assert agg.iqm(s) == pytest.approx(rliable_metrics.aggregate_iqm(s), abs=1e-12)
        assert agg.mean(s) == pytest.approx(rliable_metrics.aggregate_mean(s), abs=1e-12)
        assert agg.optimality_gap(s) == pytest.approx(rliable_metrics.aggregate_optimality_gap(s), abs=1e-12)
    for a, b in (("x", "y"), ("y", "x"), ("ties", "x"), ("x", "x")):
        assert agg.probability_of_improvement(scores[a], scores[b]) == pytest.approx(
            rliable_metrics.probability_of_improvement(scores[a], scores[b]), abs=1e-12)


def test_the_statistics_batch_over_resamples(scores):
    s = scores["x"]
    idx = agg.stratified_resamples(*s.shape, reps=7, seed=1)
    draws = np.take_along_axis(s[None], idx, axis=1)
    for f in (agg.iqm, agg.mean, agg.optimality_gap):
        assert np.allclose(f(draws), [f(d) for d in draws])
    assert np.allclose(agg.probability_of_improvement(draws, draws[::-1]),
                       [agg.probability_of_improvement(a, b) for a, b in zip(draws, draws[::-1])])


def test_the_bootstrap_resamples_runs_within_each_task_and_is_seeded(scores):
    idx = agg.stratified_resamples(10, 5, reps=200, seed=0)
    assert idx.shape == (200, 10, 5) and idx.min() >= 0 and idx.max() <= 9
    assert not np.array_equal(idx[..., 0], idx[..., 1])  # each task draws its own runs
    est, lo, hi = agg.interval(agg.iqm, scores["x"], reps=2000)
    assert lo <= est <= hi and hi - lo < 0.2
    assert agg.interval(agg.iqm, scores["x"], reps=2000) == (est, lo, hi)
    constant = np.full((6, 3), 0.4)
    assert agg.interval(agg.mean, constant, reps=100) == pytest.approx((0.4, 0.4, 0.4))


def test_score_distribution_counts_runs_above_each_threshold():
    s = np.array([[0.0, 0.5], [1.0, 0.5]])
    assert agg.score_distribution(s, np.array([-0.1, 0.0, 0.5, 0.99, 1.0])).tolist() == [1.0, 0.75, 0.25, 0.25, 0.0]


def _per_seed():
    rows = []
    for game, (floor, ceiling) in {"a": (0.1, 0.5), "b": (0.2, 0.3)}.items():
        for seed in range(4):
            rows += [dict(game=game, algo="random-uct", seed=seed, episode_reward=floor),
                     dict(game=game, algo="qcp", seed=seed, episode_reward=ceiling),
                     dict(game=game, algo="half", seed=seed, episode_reward=(floor + ceiling) / 2)]
        rows.append(dict(game=game, algo="optimal", seed=0, episode_reward=ceiling))
    return pd.DataFrame(rows)


def test_scores_run_from_random_uct_to_the_reference():
    scores, bounds = agg.normalised_scores(_per_seed(), ["qcp", "half", "random-uct", "missing"])
    assert set(scores) == {"qcp", "half", "random-uct"}
    assert np.allclose(scores["qcp"], 1.0) and np.allclose(scores["half"], 0.5) and np.allclose(scores["random-uct"], 0)
    assert bounds["ceiling_algo"] == {"a": "optimal", "b": "optimal"} and bounds["floor"] == {"a": 0.1, "b": 0.2}
    result = agg.aggregates(_per_seed(), ["qcp", "half", "random-uct"], reps=100)
    assert result["aggregates"]["half"]["iqm"] == pytest.approx([0.5, 0.5, 0.5])
    assert result["aggregates"]["qcp"]["optimality_gap"] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert result["improvement"] == {"half": [1.0, 1.0, 1.0], "random-uct": [1.0, 1.0, 1.0]}
    text = agg.aggregates_markdown(result, {"a": "Game A"})
    assert "| half | 0.50 | 0.50 | 0.50 [0.50, 0.50] |" in text and "Game A optimal" in text
