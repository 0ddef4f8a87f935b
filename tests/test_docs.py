"""Every ```python block of README.md and docs/*.md runs as written, on its own (its own imports),
in a fresh folder. A block whose first line is ``# name.py`` is a file: it is written to that folder
(where the other blocks of its page import it) and imported.

The few long examples run too, with their budgets cut by :data:`CHEAP` (each cut must still find
its text, so an example that changes is not silently run at full length)."""

from __future__ import annotations

import importlib
import re

import gymnasium as gym
import pettingzoo
import pytest

import baselines
import qcp_envs  # noqa: F401  (the built-in ids, registered before the blocks' registry snapshots)
from helpers import DOC_FILES, ROOT, forget, python_blocks, write_module_blocks

BLOCKS = [block for path in DOC_FILES for block in python_blocks(path)]

#: block id prefix (page) -> (text, replacement) cuts of the examples that train for minutes
CHEAP = {
    "README.md": [("total_timesteps=200", "total_timesteps=20")],  # as written: ~25 s on 2 busy cores
    "docs/algorithm.md": [("total_timesteps=490", "total_timesteps=20")],
    "docs/baselines.md": [("agent.learn(30_000", "agent.learn(300"), ("agent.learn(200)", "agent.learn(20)")],
    "docs/envs.md": [("learn(1_024)", "learn(512)")],
    # tests/test_third_party_game.py runs the whole check on this game
    "docs/planning_model.md": [('check_game("my/Rendezvous-v0")', 'check_game("my/Rendezvous-v0", smoke=False)')],
}


def cheap(block) -> str:
    code = block.code
    for page, cuts in CHEAP.items():
        if block.id.startswith(page + ":"):
            for text, replacement in cuts:
                if text in block.code:
                    code = code.replace(text, replacement)
    return code


def test_every_cut_still_applies():
    for page, cuts in CHEAP.items():
        codes = [b.code for b in BLOCKS if b.id.startswith(page + ":")]
        for text, _ in cuts:
            assert any(text in code for code in codes), f"{page} no longer contains {text!r}: update CHEAP"


def test_there_are_blocks_on_every_page_that_shows_code():
    pages = {b.id.split(":")[0] for b in BLOCKS}
    assert {"README.md", "docs/envs.md", "docs/planning_model.md", "docs/q_functions.md"} <= pages


@pytest.mark.parametrize("block", BLOCKS, ids=lambda b: b.id)
def test_block_runs_as_written(block, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    monkeypatch.syspath_prepend(str(tmp_path))
    modules = write_module_blocks(block.path, tmp_path)
    registries = (gym.registry, pettingzoo.parallel_registry, pettingzoo.aec_registry)
    before = [set(r) for r in registries]
    algorithms = set(baselines.registry._REGISTRY)  # a block may register an algorithm (docs/benchmark.md)
    forget(modules)
    try:
        if block.module_name:
            importlib.import_module(block.module_name)
        else:
            exec(compile(cheap(block), block.id, "exec"), {"__name__": "__main__"})
    finally:
        added = set().union(*(set(r) - b for r, b in zip(registries, before)))
        forget(modules, added)
        for name in set(baselines.registry._REGISTRY) - algorithms:
            del baselines.registry._REGISTRY[name]


METRICS_PAGE = ROOT / "docs" / "metrics.md"
#: names the metrics had before issue 36; only the page's history section and the changelog tell them
OLD_METRIC_NAMES = ("explored_states", "new_states", "simulator_steps", "reward_vs_explored_states",
                    "REWARD_VS_EXPLORED_TAG", "REWARD_VS_SIMULATOR_TAG", "reward_vs_simulator_steps")


def test_the_metrics_page_defines_every_metric_and_tag_of_the_code():
    from qcp_envs.metrics import DEFINITIONS, PLANNER_KEYS, REWARD_CURVES, SHARED_KEYS, TAGS

    text = METRICS_PAGE.read_text()
    names = {*DEFINITIONS, *TAGS, *REWARD_CURVES, *SHARED_KEYS, *PLANNER_KEYS} - {"iteration"}
    missing = sorted(n for n in names if f"`{n}`" not in text)
    assert not missing, f"docs/metrics.md does not define {missing} (qcp_envs/metrics.py has them)"
    tags = sorted(t for t in (*TAGS.values(), *REWARD_CURVES.values()) if f"`{t}`" not in text)
    assert not tags, f"docs/metrics.md does not name the TensorBoard tags {tags}"


# docs/reliability.md and docs/performance.md are being renamed on their own branches
_OLD_NAMES_PENDING = {"reliability.md", "performance.md"}


@pytest.mark.parametrize("doc", [d for d in DOC_FILES if d != METRICS_PAGE and d.name not in _OLD_NAMES_PENDING],
                         ids=lambda d: d.name)
def test_no_page_uses_a_metric_name_of_before_issue_36(doc):
    text = doc.read_text()
    old = [n for n in OLD_METRIC_NAMES if re.search(rf"\b{n}\b", text)]
    assert not old, f"{doc.name} uses {old}: today's names are in docs/metrics.md"
