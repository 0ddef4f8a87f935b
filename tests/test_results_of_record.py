"""The committed run of record (docs/results/) is data the docs are generated from: its reports
render again byte for byte from its small outputs, it covers what the protocol asks (evaluation
seeds only, >= 20 of them, planners, ablation, learners, references on every game), and no other
page of the docs carries a copy of its tables."""

from __future__ import annotations

import json
import shutil

import pandas as pd
import pytest

from eval.claims import INCONCLUSIVE, NOT_HELD, HELD, headline
from eval.configs import seed_sets
from eval.report import SMALL_OUTPUTS, render_report

from helpers import DOC_FILES, ROOT

RECORD = ROOT / "docs" / "results"
GAMES = {"coopnav", "handover", "door"}
ALGOS = {"qcp", "qcp-paper", "td-search", "vanilla-uct", "random-uct", "qcp-q0", "dqn", "ppo", "ppo-shared"}


def test_the_reports_render_again_from_the_committed_data(tmp_path):
    copy = tmp_path / "results"
    shutil.copytree(RECORD, copy)
    for name in ("results.md", "claims.md"):
        (copy / name).unlink()
    render_report(copy)
    for name in ("results.md", "claims.md"):
        assert (copy / name).read_text() == (RECORD / name).read_text(), (
            f"docs/results/{name} is not what its data renders: run python -m eval publish again")


def test_the_record_is_the_protocol_s_run():
    for name in SMALL_OUTPUTS:
        assert (RECORD / name).is_file(), name
    experiment = json.loads((RECORD / "experiment.json").read_text())
    assert not experiment["quick"] and experiment["seed_set"] == "evaluation"
    sets = seed_sets(experiment["config"])
    seeds = experiment["run_seeds"]
    assert len(seeds) >= 20 and set(seeds) <= set(sets["evaluation"]) and not set(seeds) & set(sets["tuning"])
    per_seed = pd.read_csv(RECORD / "per_seed.csv")
    ran = per_seed[per_seed["algo"].isin(ALGOS)]
    assert set(ran["game"]) == GAMES and set(ran["algo"]) == ALGOS
    assert ran.groupby(["game", "algo"])["seed"].apply(sorted).map(lambda s: s == sorted(seeds)).all()
    references = per_seed[~per_seed["algo"].isin(ALGOS)].groupby("game")["algo"].first().to_dict()
    assert references == {"coopnav": "optimal", "door": "optimal", "handover": "reference"}
    # the searched episodes the protocol asks for, per seed and planner
    config = experiment["config"]
    for game, spec in config["games"].items():
        assert int(spec.get("plan_episodes", config["plan_episodes"])) >= (2 if game == "handover" else 5)
    claims = json.loads((RECORD / "claims.json").read_text())
    assert len(headline(claims)) == 12 and {c.get("qcp") for c in claims} == {"qcp", "qcp-paper"}
    for claim in claims:
        assert claim["verdict"] in (HELD, NOT_HELD, INCONCLUSIVE) and claim["seeds"] >= 20
        assert all(t["ci95"][0] is not None and t["ci95"][0] <= t["ci95"][1] for t in claim["tests"])
    timing = json.loads((RECORD / "timing.json").read_text())
    assert timing["invocations"] and timing["sweep_wall_time_s_all_invocations"] > 0


@pytest.mark.parametrize("doc", [d for d in DOC_FILES if RECORD not in d.parents], ids=lambda d: d.name)
def test_no_other_page_copies_a_results_table(doc):
    head = "| game | algorithm | seeds | final normalized reward"
    assert head not in doc.read_text(), f"{doc.name} holds a results table: link to docs/results/results.md instead"
