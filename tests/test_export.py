"""The record as marl-eval JSON (eval/export.py), read back by marl-eval's own checks and
processing, where marl-eval installs (`make setup` installs it: its pins do not fit pandas 3, so
without its dependencies)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from eval.export import marl_eval_record

from helpers import ROOT

diagnose = pytest.importorskip("marl_eval.utils.diagnose_data_errors")
processing = pytest.importorskip("marl_eval.utils.data_processing_utils")

RECORD = ROOT / "docs" / "results"
ALGOS = ["qcp", "vanilla-uct", "random-uct", "dqn"]


def _run(iterations=6, seeds=(3, 4, 5)):
    """A run's metrics frame and per-seed table for two games (dqn: a learner, more windows)."""
    rng = np.random.default_rng(0)
    frame, per_seed = [], []
    for game, env in (("coopnav", "qcp/CoopNav-3-v0"), ("door", "qcp/DoorPassing-v1")):
        for algo in ALGOS:
            for seed in seeds:
                windows = iterations + (2 if algo == "dqn" else 0)
                for it in range(1, windows + 1):
                    frame.append(dict(game=game, env=env, algo=algo, seed=seed, iteration=it,
                                      normalized_reward=float(rng.random()), simulator_transitions=100 * it,
                                      expanded_states=np.nan if algo == "dqn" else 10.0 * it))
                per_seed.append(dict(game=game, algo=algo, seed=seed, final_reward=float(rng.random()),
                                     episode_reward=0.1 if algo == "random-uct" else float(0.2 + 0.5 * rng.random())))
        per_seed.append(dict(game=game, algo="optimal", seed=seeds[0], final_reward=0.9, episode_reward=0.8))
    return pd.DataFrame(frame), pd.DataFrame(per_seed)


def test_marl_eval_reads_the_export_and_finds_each_run():
    frame, seeds = _run()
    raw = json.loads(json.dumps(marl_eval_record(seeds, ALGOS, {"coopnav": "CoopNav-3"},
                                                 {"coopnav": "qcp/CoopNav-3-v0", "door": "qcp/DoorPassing-v1"}, frame)))
    assert set(raw) == {"CoopNav-3", "door"} and list(raw["CoopNav-3"]) == ["qcp/CoopNav-3-v0"]
    run = raw["CoopNav-3"]["qcp/CoopNav-3-v0"]["dqn"]["seed_4"]
    assert [k for k in run if k.startswith("step_")] == [f"step_{k}" for k in range(6)]  # the planners' iterations
    assert run["step_5"]["step_count"] == 600
    checks = diagnose.DiagnoseData(raw).check_data()
    assert all(all(v.values()) for v in checks.values()), checks
    processed = processing.data_process_pipeline(raw, metrics_to_normalize=[])
    matrices, _ = processing.create_matrices_for_rliable(processed, "coopnav-3", [])
    expected = seeds[(seeds["game"] == "coopnav") & (seeds["algo"] == "qcp")].sort_values("seed")["final_reward"]
    assert np.allclose(matrices["mean_normalized_reward"]["qcp"][:, 0], expected)


def test_the_record_s_export_passes_marl_eval_s_checks():
    raw = json.loads((RECORD / "marl_eval.json").read_text())
    checks = diagnose.DiagnoseData(raw).check_data()
    assert set(checks) == {"coopnav-3", "youbothandover", "doorpassing"}
    assert all(all(v.values()) for v in checks.values()), checks
    per_seed = pd.read_csv(RECORD / "per_seed.csv")
    qcp = raw["CoopNav-3"]["qcp/CoopNav-3-v0"]["qcp"]
    row = per_seed[(per_seed["game"] == "coopnav") & (per_seed["algo"] == "qcp")].iloc[0]
    assert qcp[f"seed_{row['seed']}"]["absolute_metrics"]["normalized_reward"] == [pytest.approx(row["final_reward"])]
