"""Every ```python block of README.md and docs/*.md runs as written, on its own (its own imports),
in a fresh folder. A block whose first line is ``# name.py`` is a file: it is written to that folder
(where the other blocks of its page import it) and imported. The python blocks of a user's page
(:data:`USER_PAGES`) also run in the slow tier as scripts of their own from the installed wheel.

Every shell block (```bash) carries a marker on the line before its fence, an HTML comment that
GitHub and the site do not show: ``<!-- run -->``, ``<!-- run: slow -->`` or ``<!-- not run: why
-->``; an unmarked one fails :func:`test_every_shell_block_is_marked`. A marked block runs with
``bash -e`` in a fresh folder holding its page's file blocks: a user's page (README, the site) with
the installed commands, a ``run`` block in the default tier from the checkout (``qcp-train`` and
``qcp-eval`` as pip writes them, importing the checkout) and every marked block in the slow tier
from the installed wheel; docs/benchmark.md (a checkout's page: ``python -m eval``) from the checkout.

The few long examples run too, with their budgets cut by :data:`CHEAP` and :data:`SHELL_CHEAP`
(each cut must still find its text, so an example that changes is not silently run at full length)."""

from __future__ import annotations

import importlib
import os
import re
import subprocess
import sys
import tomllib

import gymnasium as gym
import pettingzoo
import pytest

import baselines
import qcp_envs  # noqa: F401  (the built-in ids, registered before the blocks' registry snapshots)
from helpers import (DOC_FILES, ROOT, RUN, RUN_SLOW, forget, outside, python_blocks, shell_blocks,
                     write_module_blocks)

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


#: the same for the shell blocks that run (``<!-- run -->``, ``<!-- run: slow -->``)
SHELL_CHEAP = {
    "README.md": [("--timesteps 200", "--timesteps 28 --set n_simulations=4")],  # as written: ~35 s
    "docs/planning_model.md": [("--timesteps 200", "--timesteps 4 --set policy_steps=2 --set n_simulations=4")],
    "docs/benchmark.md": [("--timesteps 2000", "--timesteps 28 --set n_simulations=4"),
                          # the whole quick sweep runs in conftest.py's `quick` fixture (slow tier)
                          ("paper --quick --out", "paper --quick --games door --algos vanilla-uct random-uct "
                                                  "--seeds 1 --out")],
}
SHELL_BLOCKS = [block for path in DOC_FILES for block in shell_blocks(path)]
RUNNABLE = [block for block in SHELL_BLOCKS if block.marker in (RUN, RUN_SLOW)]
#: pages of a checkout (their commands are ``python -m ...``), run from the checkout, never the wheel
CHECKOUT_PAGES = {"docs/benchmark.md"}


def cheap(block, cuts_by_page=None) -> str:
    code = block.code
    for page, cuts in (CHEAP if cuts_by_page is None else cuts_by_page).items():
        if block.id.startswith(page + ":"):
            for text, replacement in cuts:
                if text in block.code:
                    code = code.replace(text, replacement)
    return code


def test_every_cut_still_applies():
    for name, table, blocks in (("CHEAP", CHEAP, BLOCKS), ("SHELL_CHEAP", SHELL_CHEAP, RUNNABLE)):
        for page, cuts in table.items():
            codes = [b.code for b in blocks if b.id.startswith(page + ":")]
            for text, _ in cuts:
                assert any(text in code for code in codes), f"{page} no longer contains {text!r}: update {name}"


def test_every_shell_block_is_marked():
    """A shell block says whether the tests run it: ``<!-- run -->``, ``<!-- run: slow -->`` or
    ``<!-- not run: why -->`` on the line before its fence."""
    unmarked = [b.id for b in SHELL_BLOCKS if b.marker is None]
    assert not unmarked, (f"shell blocks without a marker on the line before the fence: {unmarked} "
                          "(<!-- run -->, <!-- run: slow --> or <!-- not run: why -->)")
    assert any(b.marker == RUN for b in SHELL_BLOCKS) and any(b.marker == RUN_SLOW for b in SHELL_BLOCKS)


def test_the_markers_are_seen_where_github_and_the_site_hide_them():
    from helpers import MARKER

    for marker in ("<!-- run -->", "<!-- run: slow -->", "<!-- not run: it never exits -->"):
        assert MARKER.match(marker)
    for not_a_marker in ("<!-- run it -->", "<!-- not run -->", "<!-- not run: -->", "run"):
        assert not MARKER.match(not_a_marker), not_a_marker


def _install_lines(path) -> list[str]:
    """The install commands of a page's shell blocks (comments and spacing dropped)."""
    lines = [" ".join(line.split("#", 1)[0].split()) for b in shell_blocks(path) for line in b.code.splitlines()]
    return [line for line in lines if line.startswith(("pip install", "python -m build"))]


def test_index_and_readme_install_alike():
    """The site's first page and the README give the same install commands (the torch build first,
    the wheel with its extras), and both name the supported Pythons and the make commands."""
    index, readme = ROOT / "docs" / "index.md", ROOT / "README.md"
    lines = _install_lines(index)
    assert lines == _install_lines(readme) and len(lines) >= 3, (lines, _install_lines(readme))
    assert lines[0].startswith("pip install torch") and "[ppo-shared,ray]" in lines[-1]
    for text in (index.read_text(), readme.read_text()):
        assert "3.10" in text and "3.11" in text and "make demo" in text and "make test" in text
        assert 'pip install -e ".[dev]"' in text


def _pip_scripts(folder) -> None:
    """``qcp-train`` and ``qcp-eval`` in ``folder`` as pip writes console scripts (pyproject's
    [project.scripts]), importing what PYTHONPATH holds; and ``python``, this interpreter."""
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    folder.mkdir()
    for name, target in scripts.items():
        module, function = target.split(":")
        path = folder / name
        path.write_text(f"#!{sys.executable}\nimport sys\nfrom {module} import {function}\n"
                        f"sys.exit({function}())\n")
        path.chmod(0o755)
    _python(folder)


def _python(folder) -> None:
    """``python`` in ``folder``: this interpreter (a wrapper, since a symlink out of the venv loses it)."""
    path = folder / "python"
    path.write_text(f'#!/bin/sh\nexec "{sys.executable}" "$@"\n')
    path.chmod(0o755)


def _run_shell_block(block, folder, env) -> None:
    modules = write_module_blocks(block.path, folder)
    assert all((folder / f"{m}.py").is_file() for m in modules)
    done = subprocess.run(["bash", "-e", "-c", cheap(block, SHELL_CHEAP)], cwd=folder, env=env, capture_output=True,
                          text=True, timeout=1800)
    assert done.returncode == 0, f"{block.id} failed (exit {done.returncode}):\n{done.stdout[-2000:]}\n{done.stderr[-3000:]}"


def _page(block) -> str:
    return str(block.path.relative_to(ROOT))


def _shell_env(bin_folder, pythonpath) -> dict[str, str]:
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    env.update(PATH=os.pathsep.join([str(bin_folder), "/usr/bin", "/bin"]), PYTHONPATH=str(pythonpath),
               PYTHONSAFEPATH="1")
    return env


@pytest.mark.parametrize("block", [b for b in RUNNABLE if b.marker == RUN], ids=lambda b: b.id)
def test_shell_block_runs_as_written(block, tmp_path):
    """A ``<!-- run -->`` block, from the checkout: the commands as pip would install them."""
    _pip_scripts(tmp_path / "bin")
    work = tmp_path / "work"
    work.mkdir()
    _run_shell_block(block, work, _shell_env(tmp_path / "bin", ROOT))


@pytest.mark.slow
@pytest.mark.parametrize("block", RUNNABLE, ids=lambda b: b.id)
def test_shell_block_runs_as_written_from_the_wheel(block, tmp_path, request):
    """Every marked block: a user's page with the installed wheel's commands (no checkout on the
    path); docs/benchmark.md from the checkout (``python -m eval``), its outputs in the fresh folder."""
    work = tmp_path / "work"
    work.mkdir()
    if _page(block) in CHECKOUT_PAGES:
        _pip_scripts(tmp_path / "bin")
        env = _shell_env(tmp_path / "bin", ROOT)
    else:
        installed = request.getfixturevalue("installed")
        (tmp_path / "bin").mkdir()
        _python(tmp_path / "bin")
        env = {**_shell_env(tmp_path / "bin", installed),
               "PATH": os.pathsep.join([str(installed / "bin"), str(tmp_path / "bin"), "/usr/bin", "/bin"])}
        assert outside(installed)["PYTHONPATH"] == env["PYTHONPATH"]
    _run_shell_block(block, work, env)


#: the pages a user reads before any checkout: their python blocks also run from the installed wheel
USER_PAGES = ("README.md", "docs/index.md", "docs/envs.md", "docs/planning_model.md")


@pytest.mark.slow
@pytest.mark.parametrize("page", USER_PAGES)
def test_a_user_page_s_python_blocks_run_from_the_wheel(page, tmp_path, request):
    """Each python block of a user's page as a script of its own, with the installed wheel only on
    the path (and the page's own module blocks, as a reader would save them), in a fresh folder."""
    installed = request.getfixturevalue("installed")
    path = ROOT / page
    modules = write_module_blocks(path, tmp_path)
    scripts = [b for b in python_blocks(path) if not b.module_name]
    assert scripts, f"{page} has no python block to run"
    env = {**outside(installed, tmp_path), "MPLBACKEND": "Agg", "PYTHONWARNINGS": "ignore"}
    for block in scripts:
        script = tmp_path / f"block_{block.line}.py"
        script.write_text(cheap(block), encoding="utf-8")
        done = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                              timeout=1200)
        assert done.returncode == 0, f"{block.id} failed from the wheel:\n{done.stdout[-1500:]}\n{done.stderr[-3000:]}"
    assert all((tmp_path / f"{m}.py").is_file() for m in modules)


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
