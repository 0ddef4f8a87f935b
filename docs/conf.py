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
sys.path.insert(0, str(DOCS / "_ext"))  # the block extractor the tests use too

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


def _game_keys() -> dict[str, str]:
    """Gymnasium id -> the run of record's game key, from its experiment.json."""
    path = DOCS / "results" / "experiment.json"
    if not path.is_file():
        return {}
    games = json.loads(path.read_text())["config"]["games"]
    return {game.get("env", key): key for key, game in games.items()}


#: the recorded episodes of games without an exact optimum (scripts/record_card_episode.py)
RECORDED = {"youbot_handover": DOCS / "img" / "youbot_handover_episode.npz"}
#: where the GIFs are kept between builds, by game fingerprint and the sources that draw them
GIF_CACHE = DOCS.parent / "build" / "docs-cache"


def _source_digest(*paths) -> str:
    import hashlib

    digest = hashlib.sha1()
    for path in paths:
        digest.update(pathlib.Path(path).read_bytes())
    return digest.hexdigest()[:12]


def episode_gif(env_id: str, name: str, folder: pathlib.Path) -> tuple[str | None, str]:
    """``folder/<name>.gif``, an episode of the game (drawn, or copied from the cache), and what it
    shows; (None, why) when there is none."""
    import shutil

    from eval.runs import game_fingerprint
    from qcp_envs import cards, make_model
    from qcp_envs.optimal import StateSpaceTooLarge

    model = make_model(env_id)
    try:
        recorded = RECORDED.get(name)
        if recorded is not None and not recorded.is_file():
            return None, f"(no episode: {recorded.name} is missing; scripts/record_card_episode.py records it)"
        sources = [cards.__file__, inspect.getsourcefile(type(model))]
        if recorded is not None:
            sources.append(recorded)
        fingerprint = game_fingerprint(env_id)
        cached = GIF_CACHE / f"{name}-{fingerprint}-{_source_digest(*sources)}.gif"
        if recorded is not None:
            states, meta = cards.recorded_states(model, recorded, fingerprint)
            what = (f"An episode of vanilla-UCT's untrained search ({meta['n_simulations']} simulations per agent "
                    f"and step, seed {meta['seed']}'s start, slip included; {len(states) - 1} steps, "
                    f"{'success' if meta['success'] else 'no success'}), recorded by "
                    "`scripts/record_card_episode.py`: a picture of the game, not a result.")
            width = 320
        else:
            try:
                states = cards.optimal_states(model, seed=0)
                what = (f"The exact optimum's episode (value iteration, `qcp_envs.optimal`) from seed 0's start, "
                        f"slip included: {len(states) - 1} steps.")
            except StateSpaceTooLarge:
                states = cards.random_states(model, seed=0)
                what = "Random joint actions from seed 0's start (the game is too large for the exact optimum)."
            width = None
        target = folder / f"{name}.gif"
        if not cached.is_file():
            GIF_CACHE.mkdir(parents=True, exist_ok=True)
            for old in GIF_CACHE.glob(f"{name}-*.gif"):
                old.unlink()
            cards.episode_gif(model, states, cached, width=width)
        shutil.copyfile(cached, target)
        return target.name, what
    finally:
        model.close()


def write_card(env_id: str, folder: pathlib.Path, results_row, keys_seen: list[str]) -> str:
    from qcp_envs import cards

    name = cards.card_name(env_id)
    if name in keys_seen:
        raise RuntimeError(f"two ids have the card name {name!r}: {env_id!r} and another")
    keys_seen.append(name)
    gif, what = episode_gif(env_id, name, folder)
    image = f"../img/{name}.png" if (DOCS / "img" / f"{name}.png").is_file() else None
    more = ["The games' shared interface, their design and the paper's reading: [the games](../envs.md)."]
    text = cards.card_markdown(cards.game_card(env_id), results_row, gif=gif, image=image,
                               caption=what if gif else "", more=more if gif else [what, *more])
    (folder / f"{name}.md").write_text(text)
    return name


def example_game_card(folder: pathlib.Path, names: list[str]) -> str:
    """The card of docs/planning_model.md's example game (its ``# rendezvous_v0.py`` block),
    written exactly as a built-in game's."""
    import importlib
    import tempfile

    from doc_blocks import write_module_blocks

    with tempfile.TemporaryDirectory() as tmp:
        modules = write_module_blocks(DOCS / "planning_model.md", pathlib.Path(tmp))
        assert "rendezvous_v0" in modules, modules
        sys.path.insert(0, tmp)
        try:
            importlib.import_module("rendezvous_v0")  # registers my/Rendezvous-v0
            name = write_card("my/Rendezvous-v0", folder, None, names)
        finally:
            sys.path.remove(tmp)
    text = (folder / f"{name}.md").read_text()
    title, _, rest = text.partition("\n")
    (folder / f"{name}.md").write_text(
        f"{title} (a game of your own)\n\nThe example game of [the planning model](../planning_model.md), from its "
        "own module, carded by the same code as the built-in games.\n" + rest)
    return name


def write_env_cards() -> None:
    """docs/games/<game>.md for every built-in game and the example game (generated, not committed)."""
    import qcp_envs  # noqa: F401  (registers the ids)
    from qcp_envs.registration import BUILTIN_GAMES

    keys = _game_keys()
    results = _results_rows()
    folder = DOCS / "games"
    folder.mkdir(exist_ok=True)
    names: list[str] = []
    for env_id in BUILTIN_GAMES:
        key = keys.get(env_id)
        row = next((r for (g, a), r in results.items() if g == key and a in ("optimal", "reference")), None)
        write_card(env_id, folder, row, names)
    example_game_card(folder, names)
    toc = "\n".join(names)
    (folder / "index.md").write_text(
        "# The games\n\nOne card per built-in game, written from the registered game itself at every build "
        "(`qcp_envs.cards`), and the card of the [example game](../planning_model.md) of your own.\n\n"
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
