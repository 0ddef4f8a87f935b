"""A game's card, read from the registered game itself: what a user needs before ``gym.make``.

    from qcp_envs.cards import card_markdown, game_card
    card = game_card("my/Rendezvous-v0")     # a registered id (import the module that registers it first)
    print(card_markdown(card))

:func:`game_card` collects plain data (a :class:`GameCard`) from the game's planning model
(:class:`~qcp_envs.core.Scenario`: its action and feature names, and what it states of itself in
``action_meanings``, ``feature_units``, ``reward_summary``, ``success_summary`` and
``version_history``), its Gymnasium spec, its PettingZoo spaces and its constructor (the
keyword arguments, their defaults from ``inspect.signature`` and their meanings from the
``:param name:`` lines of the docstrings along the class's MRO). :func:`card_markdown` writes the
card as Markdown (the docs site's cards are these pages). What a game does not state reads "not
stated"; :func:`metadata_problems` finds what it states inconsistently (the "card metadata" check of
:func:`qcp_envs.testing.check_game`).

:func:`episode_gif` draws an animated episode with Pillow (the docs' dependency): the exact
optimum's (:mod:`qcp_envs.optimal`) for a game small enough to solve, or a recorded episode
replayed (:func:`recorded_states`).
"""

from __future__ import annotations

import inspect
import re
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from qcp_envs.core import GameVersion, Scenario

NOT_STATED = "not stated"
_PARAM = re.compile(r"^:param\s+(?P<names>[A-Za-z_][\w]*(?:\s*,\s*[A-Za-z_]\w*)*)\s*:\s*(?P<text>.*)$")
_VERSION = re.compile(r"-v(?P<n>\d+)$")


# ---------------------------------------------------------------------------------------------- arguments
def parameter_docs(cls: type) -> dict[str, str]:
    """``name -> meaning`` from the ``:param a:`` and ``:param a, b:`` lines (with their indented
    continuation lines) of the class docstrings and ``__init__`` docstrings along ``cls``'s MRO;
    the most derived class's line wins."""
    docs: dict[str, str] = {}
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        for doc in (klass.__dict__.get("__doc__"), getattr(init, "__doc__", None)):
            for names, text in _params_of(doc or ""):
                for name in names:
                    docs.setdefault(name, text)
    return docs


def _params_of(doc: str) -> list[tuple[list[str], str]]:
    found: list[tuple[list[str], list[str]]] = []
    current: list[str] | None = None
    for line in inspect.cleandoc(doc).splitlines():
        match = _PARAM.match(line)
        if match:
            current = [match.group("text").strip()]
            found.append(([n.strip() for n in match.group("names").split(",")], current))
        elif current is not None and line[:1].isspace() and line.strip():
            current.append(line.strip())
        else:
            current = None
    return [(names, " ".join(" ".join(parts).split()).replace("``", "`")) for names, parts in found]


def constructor_parameters(cls: type) -> list[inspect.Parameter]:
    """The keyword arguments of ``cls(...)``: its ``__init__``'s named parameters, and those of the
    next ``__init__`` along the MRO as long as one passes ``**kwargs`` on (a
    ``def __init__(self, length=6, **kwargs)`` takes the base class's ``slip_prob`` and
    ``max_cycles`` too)."""
    seen: dict[str, inspect.Parameter] = {}
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        if klass is object:
            break
        params = list(inspect.signature(init).parameters.values())[1:]
        for p in params:
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY):
                seen.setdefault(p.name, p)
        if not any(p.kind is p.VAR_KEYWORD for p in params):
            break
    return list(seen.values())


# ---------------------------------------------------------------------------------------------- consistency
def metadata_problems(model: Scenario, env_id: str | None = None) -> list[str]:
    """What the game states of itself inconsistently (empty when all agrees): action names per agent
    as many as the shared actions, meanings only for action names, one unit per feature, a
    ``:param`` for every keyword argument (and none for a keyword that does not exist), versions
    increasing, the last one the id's ``-vN``. A field not stated is no problem."""
    problems = []
    names_seen: set[str] = set()
    for agent in model.agent_names:
        names = tuple(model.agent_action_names(agent))
        names_seen.update(names)
        if len(names) != model.n_actions:
            problems.append(f"agent_action_names({agent!r}) has {len(names)} names for {model.n_actions} actions")
        if len(set(names)) != len(names):
            problems.append(f"agent_action_names({agent!r}) repeats a name: {names}")
    if not isinstance(model.action_meanings, Mapping):
        problems.append(f"action_meanings must be a mapping of action name -> meaning, got {model.action_meanings!r}")
    else:
        stray = [k for k in model.action_meanings if k not in names_seen]
        if stray:
            problems.append(f"action_meanings names {stray}, which are not action names ({sorted(names_seen)})")
    units = tuple(model.feature_units)
    if units and len(units) != model.n_features:
        problems.append(f"feature_units has {len(units)} units for {model.n_features} features")
    cls = type(model)
    docs = parameter_docs(cls)
    keywords = [p.name for p in constructor_parameters(cls)]
    undocumented = [k for k in keywords if k not in docs]
    if undocumented:
        problems.append(f"the keyword arguments {undocumented} of {cls.__name__} have no ':param name:' line in its "
                        "docstring (or a base class's)")
    history = tuple(model.version_history)
    if history:
        if not all(isinstance(v, GameVersion) for v in history):
            problems.append("version_history must hold qcp_envs.core.GameVersion entries")
        else:
            numbers = [v.version for v in history]
            if numbers != sorted(set(numbers)):
                problems.append(f"version_history must be oldest first with distinct versions, got {numbers}")
            match = _VERSION.search(env_id or "")
            if match and numbers and numbers[-1] != int(match.group("n")):
                problems.append(f"version_history ends with v{numbers[-1]} but the id {env_id!r} is "
                                f"v{match.group('n')}: the last version is the registered id's")
    return problems


# ---------------------------------------------------------------------------------------------- the card
@dataclass(frozen=True)
class ActionTable:
    """The actions of the agents ``agents`` (those that share one tuple of action names)."""

    agents: tuple[str, ...]
    rows: tuple[tuple[int, str, str], ...]  # index, name, meaning


@dataclass(frozen=True)
class Argument:
    name: str
    default: str  # this id's value (repr), or the signature's default
    meaning: str


@dataclass(frozen=True)
class GameCard:
    """Everything a card shows, as plain data."""

    env_id: str
    title: str
    summary: str
    module: str  # the module whose import registers the id
    scenario: str  # the planning model's class, module-qualified
    import_lines: tuple[str, ...]
    versions: tuple[GameVersion, ...]
    agents: tuple[str, ...]
    n_actions: int
    action_tables: tuple[ActionTable, ...]
    observation_rows: tuple[tuple[int, str, str, float, float], ...]  # index, feature, unit, low, high
    team_observation_shape: tuple[int, ...]
    agent_observation_shape: tuple[int, ...]
    state_shape: tuple[int, ...]  # the PettingZoo state (the team features)
    raw_state_dim: int  # the planning model's state vector
    reward: str
    success: str
    slip_prob: float
    max_cycles: int
    max_episode_steps: int | None
    arguments: tuple[Argument, ...]
    notes: dict[str, Any] = field(default_factory=dict)


def card_name(env_id: str) -> str:
    """The card's file name for ``env_id``: ``qcp/CoopNav-3-v0`` -> ``coop_nav_3``,
    ``qcp/DoorPassing-v1`` -> ``door_passing`` (namespace and version dropped)."""
    name = re.sub(r"-v\d+$", "", env_id.rsplit("/", 1)[-1])
    name = re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", name)
    return re.sub(r"[^0-9a-zA-Z]+", "_", name).strip("_").lower()


def _title(env_id: str) -> str:
    return re.sub(r"-v\d+$", "", env_id.rsplit("/", 1)[-1])


def _plain(value: Any) -> bool:
    return value is None or isinstance(value, (bool, int, float, str)) and not isinstance(value, np.ndarray)


def game_card(env_id: str) -> GameCard:
    """The card of the registered game ``env_id``, read from its planning model, its Gymnasium
    spec and its PettingZoo parallel env."""
    import gymnasium as gym
    import pettingzoo

    from qcp_envs.parallel_env import CooperativeParallelEnv
    from qcp_envs.registration import make_team_env

    spec = gym.spec(env_id)
    env = make_team_env(env_id)
    par = CooperativeParallelEnv(env.unwrapped.model)  # registered with PettingZoo or not
    try:
        model = env.unwrapped.model
        cls = type(model)
        module = str(spec.entry_point).partition(":")[0] if isinstance(spec.entry_point, str) else cls.__module__
        agents = tuple(par.possible_agents)
        tables: dict[tuple[str, ...], list[str]] = {}
        for agent in model.agent_names:
            tables.setdefault(tuple(model.agent_action_names(agent)), []).append(agent)
        meanings = dict(model.action_meanings)
        action_tables = tuple(ActionTable(tuple(group), tuple((i, n, meanings.get(n, NOT_STATED))
                                                              for i, n in enumerate(names)))
                              for names, group in tables.items())
        low, high = model.feature_bounds
        units = tuple(model.feature_units) or (NOT_STATED,) * model.n_features
        rows = [(i, f, u, float(lo), float(hi)) for i, (f, u, lo, hi) in
                enumerate(zip(model.feature_names, units, low, high))]
        rows += [(model.n_features + j, f"one-hot: this agent is {a}", "", 0.0, 1.0)
                 for j, a in enumerate(model.agent_names)]
        docs = parameter_docs(cls)
        arguments = []
        for p in constructor_parameters(cls):
            held = getattr(model, p.name, inspect.Parameter.empty)
            default = held if _plain(held) and held is not inspect.Parameter.empty else p.default
            shown = "required" if default is inspect.Parameter.empty else repr(default)
            arguments.append(Argument(p.name, shown, docs.get(p.name, NOT_STATED)))
        summary = inspect.cleandoc(cls.__doc__ or "").split("\n\n")[0]
        summary = " ".join(summary.split()).replace("``", "`") or NOT_STATED
        if module.startswith("qcp_envs."):
            imports = ("import gymnasium as gym", "import pettingzoo", "import qcp_envs  # registers the qcp/ ids")
        else:
            imports = ("import gymnasium as gym", "import pettingzoo", f"import {module}  # registers {env_id}")
        imports += (f'env = gym.make("{env_id}")  # the team view: joint actions, shared reward',)
        if env_id in pettingzoo.parallel_registry:
            imports += (f'par = pettingzoo.make("parallel", "{env_id}")  # one agent per robot; "aec" for turns',)
        else:
            imports = tuple(line for line in imports if line != "import pettingzoo")
        return GameCard(
            env_id=env_id, title=_title(env_id), summary=summary, module=module,
            scenario=f"{cls.__module__}.{cls.__qualname__}", import_lines=imports,
            versions=tuple(model.version_history), agents=agents, n_actions=model.n_actions,
            action_tables=action_tables, observation_rows=tuple(rows),
            team_observation_shape=tuple(env.observation_space.shape),
            agent_observation_shape=tuple(par.observation_space(agents[0]).shape),
            state_shape=tuple(par.state_space.shape), raw_state_dim=int(model.state_dim),
            reward=model.reward_summary or NOT_STATED, success=model.success_summary or NOT_STATED,
            slip_prob=float(model.slip_prob), max_cycles=int(model.max_cycles),
            max_episode_steps=spec.max_episode_steps, arguments=tuple(arguments),
        )
    finally:
        env.close()
        par.close()


def _number(x: float) -> str:
    return f"{x:g}"


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def card_markdown(card: GameCard, results_row: Mapping[str, str] | None = None, gif: str | None = None,
                  image: str | None = None, caption: str = "", more: Sequence[str] = ()) -> str:
    """The card as a Markdown page. ``results_row`` is the game's reference row of a run of record
    (a row of docs/results/results.csv: ``algo``, ``episode_reward_mean``, ``plan_success_rate_mean``);
    ``gif`` is the path of an animated episode relative to the page (``caption`` says what it
    shows), ``image`` a still shown when there is no GIF; ``more`` lines to append (links)."""
    versions = ", ".join(f"v{v.version} ({v.release})" for v in card.versions) or NOT_STATED
    lines = [f"# {card.title}", ""]
    if gif:
        lines += [f"![{card.title}: an episode]({gif})", ""] + ([f"*{caption}*", ""] if caption else [])
    elif image:
        lines += [f"![{card.title}]({image})", ""]
    lines += [card.summary, "", "```python", *card.import_lines, "```", "",
              "| | |", "| --- | --- |",
              f"| id | `{card.env_id}` |",
              f"| versions | {versions} |",
              f"| planning model | `{card.scenario}` (`qcp_envs.make_model(\"{card.env_id}\")`) |",
              f"| agents | {', '.join(f'`{a}`' for a in card.agents)} |",
              f"| team action | `MultiDiscrete([{card.n_actions}] * {len(card.agents)})`: one action per agent |",
              f"| team observation | float32 `{card.team_observation_shape}` |",
              f"| agent observation | float32 `{card.agent_observation_shape}`: the team features and a one-hot "
              "of the agent |",
              f"| state | PettingZoo `state()`: float32 `{card.state_shape}` (the team features); the planning "
              f"model's state: float64 `({card.raw_state_dim},)` |",
              "", "## Actions", ""]
    for table in card.action_tables:
        if len(card.action_tables) > 1:
            lines += [f"Agents {', '.join(f'`{a}`' for a in table.agents)}:", ""]
        lines += ["| index | action | meaning |", "| --- | --- | --- |"]
        lines += [f"| {i} | `{name}` | {_cell(meaning)} |" for i, name, meaning in table.rows]
        lines.append("")
    lines += ["## Observation", "",
              "Every agent sees the same team features (the game is fully observable), then a one-hot of its "
              "own index.", "",
              "| index | feature | unit | low | high |", "| --- | --- | --- | --- | --- |"]
    lines += [f"| {i} | `{f}` | {u} | {_number(lo)} | {_number(hi)} |" if u else f"| {i} | {f} | | {_number(lo)} | "
              f"{_number(hi)} |" for i, f, u, lo, hi in card.observation_rows]
    lines += ["", "## Reward, success, episode", "",
              f"- **Reward** (shared by the team, in [0, 1] at every step): {card.reward}",
              f"- **Success**: {card.success}",
              f"- **Slip**: with probability `slip_prob={card.slip_prob:g}` each agent's action is replaced by a "
              "uniformly drawn one (independently per agent)",
              f"- **Episode cap**: truncated after `max_cycles={card.max_cycles}` steps"
              + (f" (`max_episode_steps={card.max_episode_steps}` of the Gymnasium id)"
                 if card.max_episode_steps is not None else ""),
              "", "## Arguments", "",
              f"Keyword arguments of `gym.make(\"{card.env_id}\", ...)`, `pettingzoo.make(\"parallel\", ...)` and "
              "`qcp_envs.make_model`; the default is this id's.", "",
              "| argument | default | meaning |", "| --- | --- | --- |"]
    lines += [f"| `{a.name}` | `{_cell(a.default)}` | {_cell(a.meaning)} |" for a in card.arguments]
    if results_row is not None:
        what = ("the exact optimum (value iteration)" if results_row.get("algo") == "optimal"
                else "the stated reference")
        lines += ["", "## The run of record", "",
                  f"{what[0].upper()}{what[1:]}: episode reward {_figure(results_row, 'episode_reward_mean', 3)}, "
                  f"success by plan {_figure(results_row, 'plan_success_rate_mean', 2)} "
                  "([results](../results/results.md))."]
    lines += ["", "## Version history", ""]
    if card.versions:
        lines += ["| version | release | change |", "| --- | --- | --- |"]
        lines += [f"| v{v.version} | {v.release} | {_cell(v.change)} |" for v in card.versions]
    else:
        lines.append(NOT_STATED)
    lines += ["", *more, ""] if more else [""]
    return "\n".join(lines)


def _figure(row: Mapping[str, str], key: str, digits: int) -> str:
    try:
        return f"{float(row[key]):.{digits}f}"
    except (KeyError, TypeError, ValueError):
        return "n/a"


# ---------------------------------------------------------------------------------------------- episodes
def optimal_states(model: Scenario, seed: int = 0, max_states: int = 5_000, max_joint_actions: int = 128
                   ) -> np.ndarray:
    """The states of one episode of the exact optimum (slip included) from the start ``seed``
    draws, ``(T + 1, state_dim)``; raises :class:`qcp_envs.optimal.StateSpaceTooLarge` for a game
    too large to solve within ``max_states`` states, or with more than ``max_joint_actions``
    joint actions (a card's picture is worth a second, not a minute)."""
    from qcp_envs.optimal import OptimalPolicy, StateSpaceTooLarge

    if model.n_actions ** model.n_agents > max_joint_actions:
        raise StateSpaceTooLarge(f"{model.n_actions ** model.n_agents} joint actions, more than {max_joint_actions}")
    policy = OptimalPolicy(model, max_states=max_states)
    rng = np.random.default_rng(seed)
    state = model.initial_state(rng)
    states = [state]
    for _ in range(model.max_cycles):
        out = model.step(state, policy(state), rng)
        state = out.states[0]
        states.append(state)
        if out.terminated[0]:
            break
    return np.asarray(states)


def random_states(model: Scenario, seed: int = 0) -> np.ndarray:
    """The states of one episode of uniformly random joint actions from the start ``seed`` draws
    (a picture of a game too large for :func:`optimal_states`)."""
    rng = np.random.default_rng(seed)
    states = [model.initial_state(rng)]
    for _ in range(model.max_cycles):
        out = model.step(states[-1], rng.integers(0, model.n_actions, model.n_agents), rng)
        states.append(out.states[0])
        if out.terminated[0]:
            break
    return np.asarray(states)


def recorded_states(model: Scenario, path, fingerprint: str | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """The states of an episode recorded in ``path`` (an ``.npz`` of ``states``, ``executed`` and
    its settings, scripts/record_card_episode.py) and its settings; a ValueError when its
    ``fingerprint`` is not ``fingerprint`` (the game changed since: record it again)."""
    with np.load(path, allow_pickle=False) as data:
        meta = {k: data[k].item() for k in data.files if data[k].ndim == 0}
        states = np.asarray(data["states"], dtype=np.float64)
    if fingerprint is not None and meta.get("fingerprint") != fingerprint:
        raise ValueError(f"{path}: recorded on the game of fingerprint {meta.get('fingerprint')!r}, the game is "
                         f"{fingerprint!r} now: record it again (scripts/record_card_episode.py)")
    if states.ndim != 2 or states.shape[1] != model.state_dim:
        raise ValueError(f"{path}: states of shape {states.shape}, not (T, {model.state_dim})")
    return states, meta


def episode_gif(model: Scenario, states: np.ndarray, path, *, max_frames: int = 60, width: int | None = None,
                colours: int = 64, duration: int = 250) -> int:
    """Render ``states`` (at most ``max_frames`` of them, evenly picked, the first and last kept)
    as an animated GIF at ``path`` (``width`` pixels wide, the game's render_size by default; the
    last frame held); returns its size in bytes."""
    from PIL import Image

    picked = np.unique(np.linspace(0, len(states) - 1, min(len(states), max_frames)).round().astype(int))
    w, h = model.render_size
    if width is not None and width < w:
        w, h = width, max(1, round(h * width / w))
    frames = [Image.fromarray(np.asarray(model.render(states[i], w, h), dtype=np.uint8)) for i in picked]
    sample = frames[:: max(1, len(frames) // 8)]  # one palette for the episode, from frames across it
    strip = Image.new("RGB", (w, h * len(sample)))
    for k, frame in enumerate(sample):
        strip.paste(frame, (0, h * k))
    palette = strip.quantize(colours)
    frames = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
    durations = [duration] * (len(frames) - 1) + [duration * 6]
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=durations, loop=0, optimize=True)
    import os

    return os.path.getsize(path)


__all__ = ["GameCard", "ActionTable", "Argument", "NOT_STATED", "game_card", "card_markdown", "card_name",
           "parameter_docs", "constructor_parameters", "metadata_problems", "optimal_states", "random_states",
           "recorded_states", "episode_gif"]
