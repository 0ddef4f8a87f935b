"""Configuration files and command-line overrides, shared by ``python -m train`` and ``python -m eval``.

* :func:`load_config` reads a YAML (``.yaml`` / ``.yml``, needs pyyaml) or TOML (``.toml``) file
  into a plain dict; a config shipped in the package is also found by its name (``paper``).
* :func:`parse_set` turns ``--set KEY=VALUE`` into ``(KEY, value)``: ``KEY`` is a dotted path
  (``policy_kwargs.max_components``), ``VALUE`` a Python literal (``32``, ``0.5``, ``[1, 2]``,
  ``{'a': 1}``, ``None``, ``True``) or, failing that, a YAML scalar / flow collection
  (``true``, ``null``, ``[1, 2]``); a bare word is a string.
* :func:`set_dotted` / :func:`deep_merge` apply them to nested dicts.
* :func:`experiment_settings` resolves the experiment file (``eval/experiments/paper.yaml``) into the
  hyperparameters and budget of one (game, algorithm).
"""

from __future__ import annotations

import ast
import copy
import pathlib
import re
from typing import Any, Iterable, Mapping

from qcp_envs.checks import check_positive_int, excerpt, reject_unknown
from qcp_envs.registration import check_file_env_id

#: where the shipped config files live (package data: ``eval/experiments/``, shipped in the wheel)
CONFIG_DIR = pathlib.Path(__file__).resolve().parent / "experiments"
PAPER_CONFIG = CONFIG_DIR / "paper.yaml"

_KEY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")


class ConfigError(ValueError):
    """A config file or an override that cannot be used; the message names what was wrong."""


MAX_SEEDS = 100_000  # seeds one range may name: a typo's range must not fill memory


_SAFE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def check_file_name(what: str, value: Any) -> str:
    """``value`` as a name that can be one path component of the outputs of ``eval`` and ``train``
    (a game key, an algorithm name, a run name): letters, digits, ``.``, ``_`` and ``-``, not
    starting with ``.``; so a path built from it stays in the folder it is joined to. A ValueError
    naming ``what`` otherwise."""
    if not isinstance(value, str) or not _SAFE_NAME.fullmatch(value):
        raise ValueError(f"{what} must be a plain name (letters, digits, '.', '_', '-'; no '/', no leading '.', "
                         f"at most 128 characters), got {excerpt(value)}")
    return value


def _yaml():
    try:
        import yaml
    except ImportError as exc:  # pragma: no cover - pyyaml is installed with the project
        raise ConfigError("reading YAML needs pyyaml (pip install pyyaml), or use a .toml config") from exc
    return yaml


def packaged_configs() -> list[str]:
    """Names of the config files shipped in the package (``eval/experiments/NAME.yaml``)."""
    return sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))


def resolve_config(path: str | pathlib.Path) -> pathlib.Path:
    """The file ``path`` names: a file, else a config shipped in the package by name (``paper``,
    ``train_qcp_door``, with or without ``.yaml``), which works from an installed wheel too."""
    given = pathlib.Path(path)
    if given.is_file():
        return given
    packaged = CONFIG_DIR / (given.name if given.suffix else f"{given.name}.yaml")
    if given.parent == pathlib.Path() and packaged.is_file():
        return packaged
    raise ConfigError(f"config file {str(path)!r} does not exist; the packaged configs are "
                      f"{', '.join(packaged_configs())} (e.g. --config paper)")


#: a config file's bounds: its bytes (the packaged ones are a few kB), and the values it holds once
#: its YAML aliases are expanded (``&a [*b, *b, ...]`` nested nine deep is 366 bytes for 387
#: million values) and how deep they nest, checked before anything walks the value
MAX_CONFIG_BYTES = 1 << 20
MAX_CONFIG_VALUES = 100_000
MAX_CONFIG_DEPTH = 64


def check_config_size(data: Any, where: str) -> None:
    """A ConfigError when ``data`` holds more than :data:`MAX_CONFIG_VALUES` values, counted as a
    walk through it sees them (a value shared by YAML aliases counts each time), or nests deeper
    than :data:`MAX_CONFIG_DEPTH`; walked without recursion, and stopped at the limit."""
    seen, todo = 0, [(data, 1)]
    while todo:
        node, depth = todo.pop()
        seen += 1
        if seen > MAX_CONFIG_VALUES:
            raise ConfigError(f"{where} holds over {MAX_CONFIG_VALUES:,} values once its YAML aliases are expanded "
                              "(an alias bomb?)")
        if depth > MAX_CONFIG_DEPTH:
            raise ConfigError(f"{where} nests deeper than {MAX_CONFIG_DEPTH} levels")
        if isinstance(node, dict):
            todo.extend((v, depth + 1) for v in (*node.keys(), *node.values()))
        elif isinstance(node, (list, tuple)):
            todo.extend((v, depth + 1) for v in node)


def load_config(path: str | pathlib.Path) -> dict[str, Any]:
    """Read a YAML or TOML config file (or a packaged config by name, :func:`resolve_config`) into
    a dict (an empty file is an empty dict), within :data:`MAX_CONFIG_BYTES` and (aliases
    expanded) :data:`MAX_CONFIG_VALUES` values; YAML through the safe loader."""
    path = resolve_config(path)
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"config file {str(path)!r} cannot be read ({exc.strerror or exc})") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"config file {str(path)!r} is over the limit of {MAX_CONFIG_BYTES:,} bytes")
    suffix = path.suffix.lower()
    try:
        text = raw.decode("utf-8")
        if suffix == ".toml":
            import tomllib

            data = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            data = _yaml().safe_load(text)
        else:
            raise ConfigError(f"config file {str(path)!r}: unknown format {suffix!r}; use .yaml, .yml or .toml")
    except ConfigError:
        raise
    except Exception as exc:
        raise ConfigError(f"config file {str(path)!r} is not valid {suffix[1:].upper()}: "
                          f"{excerpt(str(exc), 200)}") from None
    check_config_size(data, f"config file {str(path)!r}")
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(path)!r} must hold a mapping at top level, got {type(data).__name__}")
    return data


def parse_value(text: str) -> Any:
    """A ``--set`` value: a Python literal, else a YAML scalar or flow collection, else a string."""
    text = text.strip()
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
        pass
    try:
        yaml = _yaml()
    except ConfigError:
        return text
    try:
        value = yaml.safe_load(text)
    except Exception as exc:
        raise ConfigError(f"cannot parse value {text!r}: not a Python literal or a YAML value ({exc})") from exc
    if isinstance(value, (dict, list)) or value is None or isinstance(value, (bool, int, float, str)):
        return value
    return text  # dates and other YAML types: keep what was typed


def parse_set(item: str) -> tuple[str, Any]:
    """``"policy_kwargs.max_components=6"`` -> ``("policy_kwargs.max_components", 6)``."""
    if "=" not in item:
        raise ConfigError(f"malformed --set {item!r}: expected KEY=VALUE, e.g. --set n_simulations=32 "
                          "or --set policy_kwargs.max_components=6")
    key, _, raw = item.partition("=")
    key = key.strip()
    if not _KEY.match(key):
        raise ConfigError(f"malformed --set {item!r}: the key {key!r} must be a dotted name of identifiers "
                          "(e.g. n_simulations or policy_kwargs.max_components)")
    if raw.strip() == "":
        raise ConfigError(f"malformed --set {item!r}: no value after '='")
    try:
        return key, parse_value(raw)
    except ConfigError as exc:
        raise ConfigError(f"malformed --set {item!r}: {exc}") from exc


def set_dotted(target: dict[str, Any], key: str, value: Any) -> dict[str, Any]:
    """Set ``target["a"]["b"] = value`` for ``key="a.b"`` (creating the inner dicts)."""
    parts = key.split(".")
    node = target
    for i, part in enumerate(parts[:-1]):
        child = node.get(part)
        if child is None:
            child = node[part] = {}
        elif not isinstance(child, dict):
            raise ConfigError(f"cannot set {key!r}: {'.'.join(parts[:i + 1])!r} is {child!r}, not a mapping")
        node = child
    node[parts[-1]] = value
    return target


def apply_sets(target: dict[str, Any], items: Iterable[str]) -> dict[str, Any]:
    for item in items:
        set_dotted(target, *parse_set(item))
    return target


def deep_merge(base: Mapping[str, Any], patch: Mapping[str, Any] | None) -> dict[str, Any]:
    """A copy of ``base`` with ``patch`` merged in recursively (patch wins; dicts merge)."""
    out = copy.deepcopy(dict(base))
    for key, value in (patch or {}).items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


# ---------------------------------------------------------------------- the experiment file
def load_experiment(path: str | pathlib.Path | None = None, quick: bool = False) -> dict[str, Any]:
    """Read an experiment file (default ``eval/experiments/paper.yaml``); with ``quick`` its ``quick:``
    section is merged over it. The result has ``games``, ``algorithms``, ``seeds`` ..."""
    config = load_config(path or PAPER_CONFIG)
    quick_patch = config.pop("quick", None)
    if quick:
        if not quick_patch:
            raise ConfigError(f"config {str(path or PAPER_CONFIG)!r} has no 'quick:' section for --quick")
        config = deep_merge(config, quick_patch)
    for needed in ("games", "algorithms"):
        if needed not in config:
            raise ConfigError(f"experiment config {str(path or PAPER_CONFIG)!r} has no {needed!r} section")
    return config


#: what an experiment file holds at top level (``quick:`` is merged by --quick and then gone)
EXPERIMENT_KEYS = ("experiment", "description", "seeds", "seed_set", "final_iterations", "eval_episodes",
                   "plan_episodes", "reference", "algorithms",
                   "extra_algorithms", "kinds", "defaults", "games", "claims")
#: what a game of ``games:`` holds besides its layers of hyperparameters
GAME_KEYS = ("env", "label", "iterations", "eval_episodes", "plan_episodes", "reference", "team_size")
#: the budget keys a layer may hold besides hyperparameters
BUDGET_KEYS = ("iterations", "timesteps_per_iteration", "timesteps")


#: the seed sets of an experiment: tuning seeds for sweeps and the choice of settings, evaluation
#: seeds for the run of record (docs/benchmark.md, "Seeds: tuning and evaluation")
SEED_SETS = ("tuning", "evaluation")
DEFAULT_SEED_SET = "evaluation"


def parse_seeds(value: Any, where: str = "seeds") -> list[int]:
    """Seed indices from ``"100-119"`` (inclusive range), ``"0,3,5"``, ``"0-19,100-119"`` (ranges and
    indices, comma-separated), ``[0, 3, 5]`` or a count ``N`` (the indices 0..N-1); a ConfigError
    naming ``where`` otherwise. Sorted, no repeats."""
    if isinstance(value, bool):
        raise ConfigError(f"{where} must be a count, a range 'FIRST-LAST' or a list of seed indices, got {excerpt(value)}")
    if isinstance(value, int):
        return list(range(_count(where, value)))
    items: list[Any] = [value]
    if isinstance(value, str):
        text = value.replace(" ", "")
        if re.fullmatch(r"\d+(-\d+)?(,\d+(-\d+)?)*", text):
            items = []
            for part in text.split(","):
                first, _, last = part.partition("-")
                if last and int(last) < int(first):
                    raise ConfigError(f"{where}: the range {part!r} ends before it starts")
                if last and int(last) - int(first) >= MAX_SEEDS:
                    raise ConfigError(f"{where}: the range {part!r} names more than {MAX_SEEDS:,} seeds")
                items += range(int(first), int(last or first) + 1)
    elif isinstance(value, (list, tuple)):
        items = list(value)
    if not items or not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in items):
        raise ConfigError(f"{where} must be a count, a range 'FIRST-LAST' or a list of seed indices >= 0, "
                          f"got {excerpt(value)}")
    if len(set(items)) != len(items):
        raise ConfigError(f"{where} names a seed twice: {value!r}")
    return sorted(items)


def seed_sets(config: Mapping[str, Any]) -> dict[str, list[int]]:
    """The experiment's seed sets: ``seeds: {tuning: 0-19, evaluation: 100-119}`` gives both (they
    must be disjoint); a plain ``seeds: N`` (or a range or list) is one set used for everything,
    for experiments that keep no tuning seeds apart."""
    seeds = config.get("seeds", 10)
    if not isinstance(seeds, Mapping):
        one = parse_seeds(seeds)
        return {name: one for name in SEED_SETS}
    reject_unknown(seeds, SEED_SETS, "seed set {key!r} in seeds", ConfigError)
    missing = [name for name in SEED_SETS if name not in seeds]
    if missing:
        raise ConfigError(f"seeds must name both sets, {' and '.join(SEED_SETS)}; missing: {missing}")
    sets = {name: parse_seeds(seeds[name], f"seeds.{name}") for name in SEED_SETS}
    shared = sorted(set(sets["tuning"]) & set(sets["evaluation"]))
    if shared:
        raise ConfigError(f"seeds.tuning and seeds.evaluation must be disjoint; both name {shared}")
    return sets


def run_seed_set(config: Mapping[str, Any]) -> str:
    """The seed set this experiment runs (``seed_set:``, default the evaluation seeds)."""
    name = config.get("seed_set", DEFAULT_SEED_SET)
    if name not in SEED_SETS:
        raise ConfigError(f"seed_set must be one of {', '.join(SEED_SETS)}, got {excerpt(name)}")
    return name


def run_seeds(config: Mapping[str, Any]) -> list[int]:
    """The seed indices the experiment runs: those of its ``seed_set``."""
    return seed_sets(config)[run_seed_set(config)]


def limit_seeds(config: dict[str, Any], count: int) -> dict[str, Any]:
    """Keep the first ``count`` seeds of the set the experiment runs (``--seeds N``)."""
    count = _count("--seeds", count)
    name, sets = run_seed_set(config), seed_sets(config)
    if not isinstance(config.get("seeds", 10), Mapping):
        config["seeds"] = sets[name][:count]
    else:
        config["seeds"] = {**config["seeds"], name: sets[name][:count]}
    return config


def describe_seeds(seeds: Iterable[int]) -> str:
    """``[100, ..., 119]`` -> ``"100-119"``; runs of more than two consecutive seeds as ranges, the
    rest comma-separated (``"0-19, 100-119"``, ``"0, 3, 5"``)."""
    seeds = sorted(seeds)
    parts, i = [], 0
    while i < len(seeds):
        j = i
        while j + 1 < len(seeds) and seeds[j + 1] == seeds[j] + 1:
            j += 1
        parts += [f"{seeds[i]}-{seeds[j]}"] if j - i >= 2 else [str(s) for s in seeds[i:j + 1]]
        i = j + 1
    return ", ".join(parts)


def _count(key: str, value: Any, minimum: int = 1) -> int:
    try:
        return check_positive_int(key, value, minimum)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def apply_experiment_sets(config: dict[str, Any], items: Iterable[str]) -> dict[str, Any]:
    """:func:`apply_sets` for an experiment: a ``--set games.G...`` must name one of its games; a
    game's env may be given as ``MODULE:ID`` here, on the command line (MODULE is imported, from
    the current folder too, and the experiment records ID), never in a file."""
    from qcp_envs.registration import import_game_module

    for item in items:
        key, value = parse_set(item)
        parts = key.split(".")
        if parts[0] == "games" and len(parts) > 1:
            reject_unknown([parts[1]], config.get("games") or {}, f"game {{key!r}} in --set {item}", ConfigError)
            if parts[2:] == ["env"] and isinstance(value, str):
                try:
                    value = import_game_module(value)
                except ValueError as exc:
                    raise ConfigError(f"--set {item}: {exc}") from None
        set_dotted(config, key, value)
    return config


def check_experiment(config: Mapping[str, Any], algorithms: Iterable[str] = ()) -> None:
    """A ConfigError that names the key, for anything in an experiment (file and ``--set`` merged)
    that would stop a run later: an unknown key (with the close matches and what is accepted),
    a count that is not a positive integer, a layer that is not a mapping. ``algorithms``: the
    registered names (each may name a layer). Hyperparameters inside the layers are checked by
    building the agents (:func:`eval.runs.check_runs`); an experiment's own ``claims:`` by
    :func:`eval.claims.check_claims_config`."""
    reject_unknown(config, EXPERIMENT_KEYS, "key {key!r} in the experiment", ConfigError)
    for key, minimum in (("final_iterations", 1), ("eval_episodes", 0), ("plan_episodes", 0)):
        if key in config:
            _count(key, config[key], minimum)
    run_seeds(config)  # both sets parse and are disjoint, the set to run exists
    for key in ("algorithms", "extra_algorithms"):
        if not isinstance(config.get(key, []), list) or not all(isinstance(a, str) for a in config.get(key, [])):
            raise ConfigError(f"{key} must be a list of algorithm names, got {excerpt(config[key])}")
    kinds = config.get("kinds") or {}
    if not isinstance(kinds, dict):
        raise ConfigError(f"kinds must be a mapping of algorithm to kind (e.g. dqn: learner), got {excerpt(kinds)}")
    layers = {"all", "planner", "learner", *kinds, *map(str, kinds.values()), *algorithms, *config["algorithms"],
              *config.get("extra_algorithms", [])}
    defaults = config.get("defaults") or {}
    if not isinstance(defaults, dict):
        raise ConfigError(f"defaults must be a mapping of layers, got {excerpt(defaults)}")
    reject_unknown(defaults, layers, "layer {key!r} in defaults", ConfigError)
    sections = [(f"defaults.{name}", layer) for name, layer in defaults.items()]
    games = config["games"]
    if not isinstance(games, dict) or not games:
        raise ConfigError(f"games must be a mapping of game name to its settings, got {excerpt(games)}")
    for name in [*games, *config["algorithms"], *config.get("extra_algorithms", [])]:
        try:  # each becomes a folder under --out: ../x would write outside it
            check_file_name(f"the game or algorithm name {name!r} (a folder of the outputs)", name)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
    for g, game in games.items():
        if not isinstance(game, dict):
            raise ConfigError(f"games.{g} must be a mapping (env, iterations, layers), got {excerpt(game)}")
        reject_unknown(game, {*GAME_KEYS, *layers}, f"key {{key!r}} in games.{g} (hyperparameters go in a layer, "
                       f"e.g. games.{g}.planner.KEY)", ConfigError)
        try:  # an id in a file is data: registered, never a module to import (--set may give MODULE:ID)
            check_file_env_id(game.get("env", g), f"games.{g}.env")
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if "team_size" in game:  # a scaling experiment's N: the game's own robots, checked
            _count(f"games.{g}.team_size", game["team_size"])
            from qcp_envs.registration import make_model

            robots = make_model(game.get("env", g)).n_agents
            if robots != game["team_size"]:
                raise ConfigError(f"games.{g}.team_size is {game['team_size']}, but its game "
                                  f"{game.get('env', g)!r} has {robots} robots")
        if "iterations" in game:
            _count(f"games.{g}.iterations", game["iterations"])
        for key in ("eval_episodes", "plan_episodes"):  # a game's own episode counts
            if key in game:
                _count(f"games.{g}.{key}", game[key], 0)
        sections += [(f"games.{g}.{name}", layer) for name, layer in game.items() if name not in GAME_KEYS]
    for where, layer in sections:
        if not isinstance(layer, dict):
            raise ConfigError(f"{where} must be a mapping of hyperparameters, got {excerpt(layer)}")
        for key in BUDGET_KEYS:
            if key in layer:
                _count(f"{where}.{key}", layer[key])


def game_key(config: Mapping[str, Any], env_id: str) -> str:
    """The key of ``config["games"]`` whose ``env`` is ``env_id`` (or which is ``env_id``)."""
    games = config.get("games", {})
    for key, game in games.items():
        if key == env_id or game.get("env") == env_id:
            return key
    raise ConfigError(f"the config has no game with env {env_id!r}; it has "
                      f"{[g.get('env', k) for k, g in games.items()]}")


def algorithm_settings(config: Mapping[str, Any], game: str, algo: str) -> dict[str, Any]:
    """Hyperparameters and budget of ``algo`` on ``game`` (a key of ``config["games"]``).

    Layers, later wins: ``defaults.all``, ``defaults.<kind>``, ``defaults.<algo>``,
    ``games.<game>.all``, ``games.<game>.<kind>``, ``games.<game>.<algo>``, where ``kind`` is
    ``config["kinds"][algo]`` (e.g. ``planner`` or ``learner``; default ``planner``).

    Returns ``{"hyperparameters": {...}, "iterations": int, "timesteps_per_iteration": int | None,
    "timesteps": int | None}``; the budget keys ``iterations``, ``timesteps_per_iteration`` and
    ``timesteps`` may sit at any layer and are taken out of the hyperparameters.
    """
    games = config["games"]
    if game not in games:
        raise ConfigError(f"unknown game {game!r}; the config has {list(games)}")
    g = games[game]
    kind = (config.get("kinds") or {}).get(algo, "planner")
    defaults = config.get("defaults") or {}
    merged: dict[str, Any] = {}
    for layer in (defaults.get("all"), defaults.get(kind), defaults.get(algo), g.get("all"), g.get(kind), g.get(algo)):
        merged = deep_merge(merged, layer or {})
    iterations = merged.pop("iterations", g.get("iterations"))
    per_iteration = merged.pop("timesteps_per_iteration", None)
    timesteps = merged.pop("timesteps", None)
    if iterations is None and timesteps is None:
        raise ConfigError(f"game {game!r} has no 'iterations' in the config")
    return {"hyperparameters": merged, "iterations": None if iterations is None else int(iterations),
            "timesteps_per_iteration": None if per_iteration is None else int(per_iteration),
            "timesteps": None if timesteps is None else int(timesteps), "kind": kind}


__all__ = ["ConfigError", "check_file_name", "packaged_configs", "resolve_config", "load_config", "parse_value",
           "parse_set", "set_dotted", "apply_sets", "deep_merge", "load_experiment", "apply_experiment_sets", "check_experiment", "game_key",
           "algorithm_settings", "CONFIG_DIR", "PAPER_CONFIG", "EXPERIMENT_KEYS", "GAME_KEYS", "BUDGET_KEYS",
           "SEED_SETS", "parse_seeds", "seed_sets", "run_seed_set", "run_seeds", "limit_seeds", "describe_seeds"]
