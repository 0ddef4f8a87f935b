"""Evaluation seeds are spent once: the ledger of the sets a record has been published on.

A folder of record (docs/results/) keeps ``seed_sets.json``, one entry per evaluation set a record
was published on: its seeds, the experiment, the commit and the hash of its settings. ``eval
publish`` refuses a run whose evaluation seeds meet a spent set unless it is that very record (same
commit, same settings): a set whose results have been read stops being held out, so a changed
experiment needs a fresh evaluation set, and the spent one joins the tuning seeds
(docs/benchmark.md, "Seeds").
"""

from __future__ import annotations

import hashlib
import json
import pathlib
from typing import Any, Mapping

from eval.configs import ConfigError, describe_seeds
from eval.files import atomic_write_text

LEDGER = "seed_sets.json"
#: the parts of a resolved experiment that choose seeds, not settings
_NOT_SETTINGS = ("seeds", "seed_set")


def settings_hash(config: Mapping[str, Any]) -> str:
    """The hash of an experiment's settings (its resolved config without the seed choice): equal
    settings, equal hash, whichever seeds they ran on."""
    settings = {k: v for k, v in config.items() if k not in _NOT_SETTINGS}
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]


def spent_sets(folder: pathlib.Path) -> list[dict[str, Any]]:
    """The ledger's entries (none when the folder has no ledger)."""
    path = pathlib.Path(folder) / LEDGER
    if not path.is_file():
        return []
    try:
        entries = json.loads(path.read_text())["spent"]
        assert isinstance(entries, list) and all(isinstance(e["seeds"], list) for e in entries)
    except (ValueError, KeyError, TypeError, AssertionError):
        raise ConfigError(f"{path}: not a ledger of spent seed sets (a JSON object with a list 'spent' of entries "
                          "with 'seeds'); restore it from git") from None
    return entries


def _spends(experiment: Mapping[str, Any]) -> bool:
    return not experiment.get("quick") and experiment.get("seed_set") == "evaluation"


def check_publishable(experiment: Mapping[str, Any], folder: pathlib.Path) -> None:
    """A ConfigError when the run of ``experiment`` (an experiment.json) would publish changed
    settings, or another commit's results, on evaluation seeds a record of ``folder`` has spent."""
    if not _spends(experiment):
        return
    seeds = set(experiment.get("run_seeds") or [])
    mine = (experiment.get("git_commit"), settings_hash(experiment.get("config") or {}))
    for entry in spent_sets(folder):
        shared = seeds & set(entry["seeds"])
        if shared and (entry.get("commit"), entry.get("settings_hash")) != mine:
            raise ConfigError(
                f"evaluation seeds {describe_seeds(shared)} were spent by the record published from commit "
                f"{str(entry.get('commit'))[:10]} (settings {entry.get('settings_hash')}; {pathlib.Path(folder) / LEDGER}); "
                "a changed experiment is published on a fresh evaluation set: give seeds.evaluation new seeds, "
                "add the spent ones to seeds.tuning, and run again")


def record_spent(experiment: Mapping[str, Any], folder: pathlib.Path, when: str) -> bool:
    """Add the run's evaluation seeds to ``folder``'s ledger (once); True when it added them."""
    if not _spends(experiment):
        return False
    entries = spent_sets(folder)
    entry = {"seeds": sorted(experiment.get("run_seeds") or []), "experiment": (experiment.get("config") or {}).get("experiment"),
             "commit": experiment.get("git_commit"), "settings_hash": settings_hash(experiment.get("config") or {}),
             "published": when}
    if any({k: e.get(k) for k in ("seeds", "commit", "settings_hash")} == {k: entry[k] for k in ("seeds", "commit", "settings_hash")}
           for e in entries):
        return False
    atomic_write_text(pathlib.Path(folder) / LEDGER, json.dumps({"spent": [*entries, entry]}, indent=1) + "\n")
    return True


__all__ = ["LEDGER", "settings_hash", "spent_sets", "check_publishable", "record_spent"]
