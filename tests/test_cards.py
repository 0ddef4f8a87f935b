"""The env cards (qcp_envs.cards): generated from the game, built-in or not, with what the game
states of itself (action meanings, feature units, reward and success lines, version history, the
``:param`` lines of its arguments) and "not stated" for what it does not."""

from __future__ import annotations

import importlib
import sys
import textwrap

import numpy as np
import pytest

import qcp_envs
from helpers import ROOT, forget, write_module_blocks
from qcp_envs import GameVersion, Scenario, make_model
from qcp_envs.cards import (NOT_STATED, card_markdown, card_name, constructor_parameters, episode_gif, game_card,
                            metadata_problems, optimal_states, parameter_docs, recorded_states)
from qcp_envs.registration import BUILTIN_GAMES
from qcp_envs.testing import card_metadata_agrees

@pytest.mark.parametrize("env_id", list(BUILTIN_GAMES))
def test_a_built_in_game_s_card_metadata_agrees_with_the_game(env_id):
    card_metadata_agrees(env_id)


@pytest.mark.parametrize("env_id", list(BUILTIN_GAMES))
def test_a_built_in_game_s_card_states_everything(env_id):
    model = make_model(env_id)
    card = game_card(env_id)
    assert card.env_id == env_id and card.agents == model.agent_names and card.versions
    # actions: one table (the agents share their actions), every action named and meant
    (table,) = card.action_tables
    assert table.agents == model.agent_names
    assert [(i, n) for i, n, _ in table.rows] == list(enumerate(model.action_names))
    assert all(meaning != NOT_STATED and meaning for _, _, meaning in table.rows)
    # observation: the features with units and bounds, then the one-hot rows
    rows = card.observation_rows
    assert len(rows) == model.observation_dim == card.agent_observation_shape[0]
    low, high = model.observation_bounds
    assert [r[0] for r in rows] == list(range(model.observation_dim))
    assert [r[1] for r in rows[: model.n_features]] == list(model.feature_names)
    assert all(r[2] in ("cells", "m") for r in rows[: model.n_features])
    assert np.allclose([r[3] for r in rows], low) and np.allclose([r[4] for r in rows], high)
    assert all("one-hot" in r[1] and r[2] == "" for r in rows[model.n_features:])
    assert card.state_shape == (model.n_features,) and card.raw_state_dim == model.state_dim
    assert NOT_STATED not in (card.reward, card.success)
    assert card.max_cycles == model.default_max_cycles and card.slip_prob == 0.05
    # arguments: every keyword with its default and its meaning, the base class's too
    names = [a.name for a in card.arguments]
    assert names[-2:] == ["slip_prob", "max_cycles"] and all(a.meaning != NOT_STATED for a in card.arguments)
    assert {a.name: a.default for a in card.arguments}["max_cycles"] == str(model.default_max_cycles)
    text = card_markdown(card, {"algo": "optimal", "episode_reward_mean": "12.3456",
                                "plan_success_rate_mean": "0.9"}, gif="x.gif", caption="what it shows")
    for needed in ("## Actions", "## Observation", "## Arguments", "## Version history", "![", "x.gif",
                   "*what it shows*", "exact optimum (value iteration): episode reward 12.346, success by plan 0.90",
                   f'gym.make("{env_id}")', "import qcp_envs", f"| 0 | `{model.action_names[0]}` |"):
        assert needed in text, needed
    model.close()


def test_the_card_names_drop_namespace_and_version():
    assert card_name("qcp/CoopNav-3-v0") == "coop_nav_3"
    assert card_name("qcp/CoopNav-8-v0") == "coop_nav_8"
    assert card_name("qcp/DoorPassing-v1") == "door_passing" == card_name("qcp/DoorPassing-v0")
    assert card_name("qcp/YoubotHandover-v12") == "youbot_handover"
    assert card_name("my/Rendezvous-v0") == "rendezvous" and card_name("Plain") == "plain"
    assert len({card_name(e) for e in BUILTIN_GAMES}) == len(BUILTIN_GAMES)


class _Base(Scenario):
    """A base.

    :param size, depth: two arguments
        on two lines.
    :param slip_prob: overridden here.
    """

    def __init__(self, size: int = 3, depth: int = 2, **kwargs) -> None:
        super().__init__(**kwargs)


class _Derived(_Base):
    """A derived game.

    :param colour: the colour (``red``).
    """

    def __init__(self, colour: str = "red", **kwargs) -> None:
        super().__init__(**kwargs)


def test_param_lines_are_read_along_the_mro():
    docs = parameter_docs(_Derived)
    assert docs["colour"] == "the colour (`red`)."
    assert docs["size"] == docs["depth"] == "two arguments on two lines."
    assert docs["slip_prob"] == "overridden here."  # the most derived line wins over Scenario's
    assert docs["max_cycles"] == "episode length after which the shells truncate."
    params = constructor_parameters(_Derived)
    assert [p.name for p in params] == ["colour", "size", "depth", "slip_prob", "max_cycles"]
    assert [p.default for p in params][:3] == ["red", 3, 2]


@pytest.fixture(scope="module")
def rendezvous(tmp_path_factory):
    """docs/planning_model.md's example game and two variants of it, each registered in a module."""
    folder = tmp_path_factory.mktemp("card_games")
    assert "rendezvous_v0" in write_module_blocks(ROOT / "docs" / "planning_model.md", folder)
    (folder / "card_variants_v0.py").write_text(textwrap.dedent('''
        from qcp_envs import register_game
        from qcp_envs.parallel_env import game_constructors
        from qcp_envs.vector_env import vector_constructor
        from rendezvous_v0 import Rendezvous


        class Bare(Rendezvous):
            """A game that states nothing of itself."""

            action_meanings = {}
            feature_units = ()
            reward_summary = success_summary = ""
            version_history = ()


        class Crane(Rendezvous):
            """robot_1 is a crane: its actions have names of their own.

            :param length: cells of the line.
            """

            action_meanings = {"stay": "stays", "lower": "lowers the hook"}

            def agent_action_names(self, agent):
                return ("stay", "lower", "raise") if agent == "robot_1" else self.action_names


        env, raw_env, parallel_env, team_env = game_constructors(Bare, "bare_v0")
        vector_env = vector_constructor(Bare)
        register_game("my/Bare-v0", __name__, max_episode_steps=20)
        '''))
    (folder / "card_crane_v0.py").write_text(textwrap.dedent('''
        from qcp_envs import register_game
        from qcp_envs.parallel_env import game_constructors
        from qcp_envs.vector_env import vector_constructor
        from card_variants_v0 import Crane

        env, raw_env, parallel_env, team_env = game_constructors(Crane, "crane_v0")
        vector_env = vector_constructor(Crane)
        register_game("my/Crane-v0", __name__, max_episode_steps=20)
        '''))
    modules = ["rendezvous_v0", "card_variants_v0", "card_crane_v0"]
    ids = ["my/Rendezvous-v0", "my/Bare-v0", "my/Crane-v0"]
    forget(modules, ids)
    sys.path.insert(0, str(folder))
    for name in modules:
        importlib.import_module(name)
    yield sys.modules["card_variants_v0"]
    sys.path.remove(str(folder))
    forget(modules, ids)


def test_the_example_game_s_card_is_generated_the_same_way(rendezvous):
    card = game_card("my/Rendezvous-v0")
    assert card.module == "rendezvous_v0" and "import rendezvous_v0  # registers my/Rendezvous-v0" in card.import_lines
    assert [(n, m) for _, n, m in card.action_tables[0].rows] == [
        ("stay", "stay in the cell"), ("left", "one cell left; at the end, stays"),
        ("right", "one cell right; at the end, stays")]
    assert [a.name for a in card.arguments] == ["length", "slip_prob", "max_cycles"]
    assert card.arguments[0].default == "6" and card.arguments[0].meaning == "cells of the line (at least 3)."
    assert card.versions == (GameVersion(0, "1.0", "the first version"),)
    assert not metadata_problems(make_model("my/Rendezvous-v0"), "my/Rendezvous-v0")
    text = card_markdown(card)
    assert NOT_STATED not in text and "## Version history" in text and "## The run of record" not in text


def test_a_bare_game_s_card_says_not_stated(rendezvous):
    card = game_card("my/Bare-v0")
    assert all(m == NOT_STATED for _, _, m in card.action_tables[0].rows)
    assert all(r[2] == NOT_STATED for r in card.observation_rows[:2])
    assert card.reward == card.success == NOT_STATED and card.versions == ()
    assert card.summary == "A game that states nothing of itself."
    text = card_markdown(card)
    assert text.count(NOT_STATED) == 3 + 2 + 2 + 2  # actions, units, reward and success, versions (and row)
    assert "## Version history\n\nnot stated" in text
    assert "pettingzoo.make" in text  # registered with PettingZoo: the import lines say how to make it
    card_metadata_agrees("my/Bare-v0")  # nothing stated: nothing inconsistent


def test_per_agent_action_names_give_one_table_per_group(rendezvous):
    card = game_card("my/Crane-v0")
    first, second = card.action_tables
    assert first.agents == ("robot_0",) and second.agents == ("robot_1",)
    assert [(n, m) for _, n, m in second.rows] == [("stay", "stays"), ("lower", "lowers the hook"),
                                                  ("raise", NOT_STATED)]
    assert "Agents `robot_1`:" in card_markdown(card)
    card_metadata_agrees("my/Crane-v0")


def test_inconsistent_metadata_is_named(rendezvous):
    crane = rendezvous.Crane

    class Wrong(crane):
        """:param length: documented.
        :param ghost: no such argument."""

        action_meanings = {"fly": "no such action"}
        feature_units = ("cells",)
        version_history = (GameVersion(1, "0.2", "b"), GameVersion(0, "0.1", "a"))

        def __init__(self, length: int = 6, undocumented: int = 1, **kwargs):
            super().__init__(length=length, **kwargs)

        def agent_action_names(self, agent):
            return ("stay", "stay") if agent == "robot_1" else self.action_names

    problems = "\n".join(metadata_problems(Wrong(), "my/Wrong-v3"))
    for needed in ("agent_action_names('robot_1') repeats a name", "action_meanings names ['fly']",
                   "feature_units has 1 units for 2 features", "['undocumented'] of Wrong have no ':param name:'",
                   "oldest first with distinct versions, got [1, 0]"):
        assert needed in problems, needed

    class Ahead(rendezvous.Bare):
        version_history = (GameVersion(0, "0.1", "a"), GameVersion(1, "0.2", "b"))

    assert metadata_problems(Ahead(), "my/Ahead-v1") == []
    (problem,) = metadata_problems(Ahead(), "my/Ahead-v0")
    assert "ends with v1 but the id 'my/Ahead-v0' is v0" in problem


def test_check_game_names_the_card_metadata_check(rendezvous, monkeypatch):
    monkeypatch.setattr(rendezvous.Bare, "feature_units", ("cells",))
    with pytest.raises(AssertionError, match="feature_units has 1 units for 2 features"):
        card_metadata_agrees("my/Bare-v0")


def test_an_episode_gif_is_small_and_animated(tmp_path):
    from PIL import Image

    model = make_model("qcp/CoopNav-3-v0")
    states = optimal_states(model, seed=0)
    size = episode_gif(model, states, tmp_path / "e.gif", max_frames=8, width=200)
    with Image.open(tmp_path / "e.gif") as image:
        assert image.is_animated and image.n_frames == min(8, len(states)) and image.size == (200, 200)
    assert size < 300_000
    robots = states[-1].reshape(model.n_agents, 4)
    assert np.array_equal(robots[:, :2], robots[:, 2:])  # the optimum brought every robot home


@pytest.mark.slow
def test_the_recorded_youbot_episode_replays_through_the_dynamics():
    """docs/img/youbot_handover_episode.npz is an episode of today's game: its fingerprint is the
    game's and every step is the game's dynamics of the recorded executed actions (a changed
    game fails here until scripts/record_card_episode.py records it again)."""
    from eval.runs import game_fingerprint

    path = ROOT / "docs" / "img" / "youbot_handover_episode.npz"
    model = make_model("qcp/YoubotHandover-v0")
    try:
        states, meta = recorded_states(model, path, game_fingerprint("qcp/YoubotHandover-v0"))
        with np.load(path) as data:
            executed = data["executed"].astype(np.int64)
        assert meta["algo"] == "vanilla-uct" and len(executed) == len(states) - 1 <= model.max_cycles
        assert path.stat().st_size < 20_000
        nxt, _, success = model.dynamics(states[:-1], executed)
        assert np.allclose(nxt, states[1:], rtol=0, atol=1e-9)
        assert bool(success[-1]) == meta["success"] and not success[:-1].any()
        with pytest.raises(ValueError, match="record it again"):
            recorded_states(model, path, "0" * 12)
    finally:
        model.close()
