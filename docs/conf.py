"""Sphinx configuration of the qcp-bench site: the markdown pages of docs/ (MyST), an env card per
built-in game written from the registered games themselves at every build, the API from the
docstrings, and the run of record from docs/results/. Build: ``make docs`` (warnings are errors)."""

from __future__ import annotations

import csv
import inspect
import json
import pathlib
import sys

DOCS = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(DOCS.parent))  # a checkout's packages, installed or not

project = "qcp-bench"
author = "qcp-bench developers"
copyright = "2026, qcp-bench developers"
extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.napoleon"]
source_suffix = {".md": "markdown"}
root_doc = "index"
exclude_patterns = ["_build"]
html_theme = "furo"
html_title = "qcp-bench"
myst_heading_anchors = 4             # [text](page.md#a-heading) links resolve
myst_enable_extensions = ["colon_fence"]
autodoc_member_order = "bysource"
autodoc_typehints = "description"


def _results_rows() -> dict[tuple[str, str], dict[str, str]]:
    path = DOCS / "results" / "results.csv"
    if not path.is_file():
        return {}
    with path.open(newline="") as f:
        return {(r["game"], r["algo"]): r for r in csv.DictReader(f)}


def _number(row: dict[str, str], key: str, digits: int) -> str:
    try:
        return f"{float(row[key]):.{digits}f}"
    except (KeyError, ValueError):
        return "n/a"


def env_card(env_id: str, module_name: str, game_key: str, results: dict) -> str:
    """One game's card: what a user needs before ``gym.make``, read from the game itself."""
    import importlib

    import gymnasium as gym

    from qcp_envs.core import DEFAULT_SLIP_PROB

    module = importlib.import_module(module_name)
    scenario = next(getattr(module, n) for n in module.__all__ if n.endswith("Scenario"))
    env = gym.make(env_id)
    par = module.parallel_env()
    agent = par.possible_agents[0]
    signature = inspect.signature(scenario.__init__)
    defaults = ", ".join(f"`{p.name}={p.default!r}`" for p in signature.parameters.values()
                         if p.default is not inspect.Parameter.empty)
    doc = inspect.cleandoc(scenario.__doc__ or "").split("\n\n")[0].replace("``", "`")
    title = module.__doc__.split(":")[0].strip()
    image = module_name.rsplit(".", 1)[1].removesuffix("_v0")
    lines = [f"# {title}", "", f"![{title}](../img/{image}.png)", "", doc, "", "| | |", "| --- | --- |",
             f"| Gymnasium id | `{env_id}`: `gym.make(\"{env_id}\")`, `gym.make_vec(\"{env_id}\", num_envs=8)` |",
             f"| PettingZoo | `{module_name}.parallel_env()`, `.env()` (AEC); agents {', '.join(f'`{a}`' for a in par.possible_agents)} |",
             f"| team observation | `{env.observation_space}` |",
             f"| team action | `{env.action_space}` |",
             f"| per-agent observation / action | `{par.observation_space(agent)}` / `{par.action_space(agent)}` |",
             "| reward | shared by the team, in [0, 1] at every step |",
             f"| stochastic outcomes | `slip_prob={DEFAULT_SLIP_PROB}`: each robot's action is replaced, independently, by a uniformly drawn one |",
             f"| episode | ends on success; truncated after `max_cycles={scenario.default_max_cycles}` steps |",
             f"| constructor defaults | {defaults} |"]
    env.close()
    par.close()
    ref = next((row for (g, a), row in results.items() if g == game_key and a in ("optimal", "reference")), None)
    if ref is not None:
        what = "the exact optimum (value iteration)" if ref["algo"] == "optimal" else "the stated reference"
        lines.append(f"| {what}, run of record | episode reward {_number(ref, 'episode_reward_mean', 3)}, "
                     f"success by plan {_number(ref, 'plan_success_rate_mean', 2)} "
                     f"([results](../results/results.md)) |")
    lines += ["", f"The game's full description, its design and the paper's reading: [the games](../envs.md).", ""]
    return "\n".join(lines)


def _game_keys() -> dict[str, str]:
    """Gymnasium id -> the run of record's game key, from its experiment.json."""
    path = DOCS / "results" / "experiment.json"
    if not path.is_file():
        return {}
    games = json.loads(path.read_text())["config"]["games"]
    return {game.get("env", key): key for key, game in games.items()}


def write_env_cards() -> None:
    """docs/games/<game>.md for every built-in game (generated, not committed)."""
    import qcp_envs  # noqa: F401  (registers the ids that env_card makes)
    from qcp_envs.registration import BUILTIN_GAMES

    keys = _game_keys()
    results = _results_rows()
    folder = DOCS / "games"
    folder.mkdir(exist_ok=True)
    names = []
    for env_id, module_name in BUILTIN_GAMES.items():
        name = module_name.rsplit(".", 1)[1].removesuffix("_v0")
        (folder / f"{name}.md").write_text(env_card(env_id, module_name, keys.get(env_id, name), results))
        names.append(name)
    toc = "\n".join(names)
    (folder / "index.md").write_text(
        "# The games\n\nOne card per built-in game, written from the registered game itself at every build.\n\n"
        f"```{{toctree}}\n:maxdepth: 1\n\n{toc}\n```\n")


LEADERBOARD_SOURCES = ("results.csv", "per_seed.csv", "claims.json", "experiment.json")


def write_leaderboard() -> None:
    """docs/leaderboard/index.md (generated, not committed): eval/report.py's leaderboard of the run
    of record in docs/results/, cached in build/docs-cache/ by the hash of its inputs and renderer
    (its aggregates' 10,000 bootstrap resamples take a few seconds)."""
    import hashlib

    folder = DOCS / "leaderboard"
    folder.mkdir(exist_ok=True)
    results = DOCS / "results"
    if not (results / "results.csv").is_file():
        (folder / "index.md").write_text("# Leaderboard\n\nNo run of record in docs/results/ yet "
                                         "(docs/benchmark.md says how one is made).\n")
        return
    digest = hashlib.sha256()
    for path in [*(results / n for n in LEADERBOARD_SOURCES),
                 *sorted((DOCS.parent / "eval").glob("*.py"))]:
        digest.update(path.read_bytes() if path.is_file() else b"-")
    cache = DOCS.parent / "build" / "docs-cache" / f"leaderboard-{digest.hexdigest()[:16]}.md"
    if cache.is_file():
        text = cache.read_text()
    else:
        from eval.report import leaderboard_markdown

        text = leaderboard_markdown(results, results_link="../results/results.md",
                                    claims_link="../results/claims.md")
        cache.parent.mkdir(parents=True, exist_ok=True)
        for old in cache.parent.glob("leaderboard-*.md"):
            old.unlink()
        cache.write_text(text)
    (folder / "index.md").write_text(text)


write_env_cards()
write_leaderboard()
