"""The committed run of record (docs/results/) is data the docs are generated from: its reports
render again byte for byte from its small outputs, it covers what the protocol asks (evaluation
seeds only, >= 20 of them, planners, ablation, learners, references on every game), every game id
it names is registered and stands for the game it ran (tests/data/game_versions.json), and no
other page of the docs carries a copy of its tables."""

from __future__ import annotations

import json
import re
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


def _record_env_ids():
    ids = set()

    def walk(value):
        if isinstance(value, dict):
            for key, item in value.items():
                walk(key)
                walk(item)
        elif isinstance(value, list):
            for item in value:
                walk(item)
        elif isinstance(value, str) and re.fullmatch(r"[\w.-]+/[\w.-]+-v\d+", value):
            ids.add(value)

    for path in RECORD.glob("*.json"):
        walk(json.loads(path.read_text()))
    return ids


def test_every_env_id_of_the_record_is_registered_with_its_pinned_fingerprint():
    import gymnasium as gym

    import qcp_envs  # noqa: F401  (registers the games)
    from qcp_envs.registration import make_model
    from qcp_envs.versions import game_fingerprint, model_digest

    pins = json.loads((ROOT / "tests" / "data" / "game_versions.json").read_text())["games"]
    ids = _record_env_ids()
    experiment = json.loads((RECORD / "experiment.json").read_text())
    assert ids >= {game["env"] for game in experiment["config"]["games"].values()}
    for env_id in sorted(ids):
        assert env_id in gym.registry, f"docs/results names {env_id}, which is not registered"
        assert env_id in pins, env_id
        assert model_digest(make_model(env_id)) == pins[env_id]["model_digest"], env_id
    door = experiment["config"]["games"]["door"]["env"]  # renamed from -v0 since issue 41 (amended)
    assert door == "qcp/DoorPassing-v1" and "qcp/DoorPassing-v0" not in ids
    assert f"fingerprint {game_fingerprint(door)}" in experiment["amended"]  # a lattice game: exact on any CPU


@pytest.mark.parametrize("doc", [d for d in DOC_FILES if RECORD not in d.parents], ids=lambda d: d.name)
def test_no_other_page_copies_a_results_table(doc):
    head = "| game | algorithm | seeds | final normalized reward"
    assert head not in doc.read_text(), f"{doc.name} holds a results table: link to docs/results/results.md instead"
