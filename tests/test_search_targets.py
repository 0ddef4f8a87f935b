"""scripts/search_targets.py: issue 23's targets on a finished run folder, with the claims' paired
intervals and verdicts, on a door run whose answer is known by construction."""

from __future__ import annotations

import importlib.util
import json
import pathlib

import pandas as pd
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOOR = "qcp/DoorPassing-v1"


@pytest.fixture(scope="module")
def search_targets():
    spec = importlib.util.spec_from_file_location("search_targets", ROOT / "scripts" / "search_targets.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def door_run(folder: pathlib.Path, qcp_success: list[float], qcp_ratio: float, vanilla_success: float = 1.0):
    rows = []
    for algo in ("qcp", "vanilla-uct"):
        for seed in range(len(qcp_success)):
            explored = 0
            for it in range(1, 8):
                new = (qcp_ratio if algo == "qcp" else 1.0) * (1000 + 100 * seed + 10 * it)
                explored += new
                success = qcp_success[seed] if algo == "qcp" else vanilla_success
                rows.append(dict(game="door", env=DOOR, algo=algo, seed=100 + seed, iteration=it,
                                 normalized_reward=0.2, expanded_states=explored, new_expanded_states=new,
                                 distinct_states=explored, new_distinct_states=new, simulator_transitions=10 * it,
                                 cpu_seconds=0.1 * it, iteration_time=0.1, plan_success_rate=success,
                                 plan_episodes=5))
    folder.mkdir()
    pd.DataFrame(rows).to_csv(folder / "metrics.csv", index=False)
    (folder / "experiment.json").write_text(json.dumps({"config": {"final_iterations": 5}}))
    return folder


def test_the_door_targets_follow_the_per_seed_numbers(search_targets, tmp_path):
    (met,) = search_targets.evaluate(door_run(tmp_path / "met", [1.0] * 10, 0.40))
    verdicts = {t["statistic"]: t for t in met["tests"]}
    assert all(t["verdict"] == "HELD" for t in met["tests"]) and len(verdicts) == 4
    assert verdicts["Q-CP / vanilla-UCT states, last iterations"]["estimate"] == pytest.approx(0.40)
    # three of ten runs never pass, the others always: success 0.7, 30 % never pass, more states
    (missed,) = search_targets.evaluate(door_run(tmp_path / "missed", [0.0, 1.0, 1.0] * 3 + [1.0], 0.60))
    verdicts = {t["statistic"]: t["verdict"] for t in missed["tests"]}
    assert verdicts["Q-CP / vanilla-UCT states, last iterations"] == "NOT HELD"
    assert verdicts["share of Q-CP runs that never pass"] != "HELD"
    assert verdicts["Q-CP - vanilla-UCT success by plan"] != "HELD"
    assert missed["success_by_seed"]["qcp"][:3] == [0.0, 1.0, 1.0]


def test_the_script_prints_a_table_and_writes_json(search_targets, tmp_path, capsys):
    folder = door_run(tmp_path / "run", [1.0] * 10, 0.40)
    search_targets.main([str(folder), "--json", str(tmp_path / "t.json")])
    out = capsys.readouterr().out
    assert "| door | Q-CP success by plan >= 0.8 | 1.000 |" in out and "MET" in out
    assert json.loads((tmp_path / "t.json").read_text())[0]["game"] == "door"
