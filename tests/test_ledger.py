"""Evaluation seeds are spent once (eval/ledger.py): `eval publish` records the set a record is
published on and refuses changed settings on it; the committed record and the experiment file agree
with the ledger."""

from __future__ import annotations

import json
import shutil

import pytest

from eval.__main__ import main
from eval.configs import load_experiment, PAPER_CONFIG, seed_sets
from eval.ledger import LEDGER, settings_hash, spent_sets

from helpers import ROOT

RECORD = ROOT / "docs" / "results"


def _finished_run(tmp_path):
    """A finished run's folder: the record's small outputs and figures (no ledger: a run has none)."""
    out = tmp_path / "run"
    shutil.copytree(RECORD, out)
    (out / LEDGER).unlink()
    return out


def test_the_settings_hash_ignores_the_seed_choice_only():
    config = load_experiment(PAPER_CONFIG)
    other_seeds = {**config, "seeds": {"tuning": "0-9", "evaluation": "300-319"}, "seed_set": "tuning"}
    assert settings_hash(other_seeds) == settings_hash(config)
    changed = json.loads(json.dumps(config))
    changed["games"]["door"]["iterations"] += 1
    assert settings_hash(changed) != settings_hash(config)


def test_publish_spends_the_set_once_and_refuses_changed_settings_on_it(tmp_path, capsys):
    out, to = _finished_run(tmp_path), tmp_path / "record"
    assert main(["publish", "--out", str(out), "--to", str(to)]) == 0
    experiment = json.loads((out / "experiment.json").read_text())
    [entry] = spent_sets(to)
    assert entry["seeds"] == sorted(experiment["run_seeds"]) and entry["commit"] == experiment["git_commit"]
    assert entry["settings_hash"] == settings_hash(experiment["config"])
    assert main(["publish", "--out", str(out), "--to", str(to)]) == 0  # the same record again: allowed, once
    assert len(spent_sets(to)) == 1
    experiment["config"]["games"]["door"]["iterations"] += 1  # a changed experiment on the same seeds
    (out / "experiment.json").write_text(json.dumps(experiment))
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        main(["publish", "--out", str(out), "--to", str(to)])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    seeds = f"{min(experiment['run_seeds'])}-{max(experiment['run_seeds'])}"
    assert "were spent by the record" in err and "fresh evaluation set" in err and seeds in err
    assert len(spent_sets(to)) == 1 and json.loads((to / "experiment.json").read_text())["git_commit"] == entry["commit"]


def test_tuning_and_quick_runs_spend_nothing(tmp_path):
    out, to = _finished_run(tmp_path), tmp_path / "record"
    experiment = json.loads((out / "experiment.json").read_text())
    for change in ({"seed_set": "tuning"}, {"quick": True}):
        (out / "experiment.json").write_text(json.dumps({**experiment, **change}))
        assert main(["publish", "--out", str(out), "--to", str(to)]) == 0
        assert spent_sets(to) == []


def test_the_record_is_in_the_ledger_and_the_experiment_runs_a_fresh_set():
    experiment = json.loads((RECORD / "experiment.json").read_text())
    entries = spent_sets(RECORD)
    assert {"seeds": sorted(experiment["run_seeds"]), "commit": experiment["git_commit"],
            "settings_hash": settings_hash(experiment["config"])} in [
        {k: e[k] for k in ("seeds", "commit", "settings_hash")} for e in entries]
    sets = seed_sets(load_experiment(PAPER_CONFIG))
    spent = {s for e in entries for s in e["seeds"]}
    assert not spent & set(sets["evaluation"]), "paper.yaml's evaluation seeds include spent ones"
    assert spent <= set(sets["tuning"]), "a spent evaluation set joins the tuning seeds"


def test_a_damaged_ledger_is_one_line(tmp_path, capsys):
    out, to = _finished_run(tmp_path), tmp_path / "record"
    to.mkdir()
    (to / LEDGER).write_text('{"spent": 3}')
    with pytest.raises(SystemExit):
        main(["publish", "--out", str(out), "--to", str(to)])
    assert "not a ledger of spent seed sets" in capsys.readouterr().err


def test_a_run_with_planned_runs_left_out_is_not_published_and_its_report_says_so(tmp_path, capsys):
    """A run CSV that failed its check (or never came) leaves its run out of every table: the
    rendered header names it, and publishing such a folder is refused (the record's two dropped
    runs were found only by counting)."""
    import pandas as pd

    from eval.report import run_header

    out, to = _finished_run(tmp_path), tmp_path / "record"
    seeds = pd.read_csv(out / "per_seed.csv")
    experiment = json.loads((out / "experiment.json").read_text())
    assert "left out" not in run_header(experiment, seeds)  # the record is whole
    dropped = seeds[(seeds["algo"] == "qcp") & (seeds["game"] == "door")].index[:2]
    names = [f"door/qcp/{int(s)}" for s in seeds.loc[dropped, "seed"]]
    seeds.drop(index=dropped).to_csv(out / "per_seed.csv", index=False)
    header = run_header(experiment, pd.read_csv(out / "per_seed.csv"))
    assert f"2 of {experiment['runs']} planned runs are left out" in header and all(n in header for n in names)
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        main(["publish", "--out", str(out), "--to", str(to)])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and names[0] in err and "eval paper --out" in err and not to.exists()
