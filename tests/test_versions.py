"""Versioned ids (issue 41): a game whose model changed between releases gets a new version; the
old one, when its code is gone, is not registered and is refused everywhere with one line naming
its successor; each built-in id is pinned to what it stands for (tests/data/game_versions.json;
test_results_of_record.py checks the record's ids against the pins)."""

from __future__ import annotations

import importlib
import json
import re

import gymnasium as gym
import pettingzoo
import pytest

import qcp_envs
from eval.configs import ConfigError, check_experiment, load_experiment
from qcp_agents.serialization import ModelFileError
from qcp_envs.registration import RETIRED_GAMES, check_file_env_id, make_team_env, successor
from qcp_envs.registration import make_model
from qcp_envs.versions import game_pin, model_digest

from helpers import ROOT

OLD, NEW = "qcp/DoorPassing-v0", "qcp/DoorPassing-v1"
PINS = json.loads((ROOT / "tests" / "data" / "game_versions.json").read_text())
SMALL = dict(policy_steps=2, n_simulations=3, rollout={"length": 2})


def one_line_naming_new(message: str) -> bool:
    return "\n" not in message.strip() and NEW in message and "Traceback" not in message


# ---------------------------------------------------------------------- the old door is refused
def test_the_old_door_is_not_registered_and_its_successor_is():
    assert OLD not in gym.registry and NEW in gym.registry and NEW in qcp_envs.GAMES
    assert OLD not in pettingzoo.parallel_registry and OLD not in pettingzoo.aec_registry
    assert RETIRED_GAMES == {OLD: NEW} == PINS["retired"]
    assert successor(OLD) == NEW
    assert successor(NEW) is None and successor("qcp/CoopNav-3-v0") is None  # registered
    assert successor("qcp/Mars-v0") is None and successor("not an id!") is None and successor(3) is None


def test_gym_make_names_the_successor():
    with pytest.raises(gym.error.DeprecatedEnv) as exc:  # gymnasium's own message
        gym.make(OLD)
    assert one_line_naming_new(str(exc.value)), exc.value


@pytest.mark.parametrize("kind", ["parallel", "aec"])
def test_pettingzoo_make_names_the_successor(kind):
    with pytest.raises(Exception) as exc:  # pettingzoo's own VersionNotFound: "Available version: v1"
        pettingzoo.make(kind, OLD)
    message = str(exc.value)
    assert "\n" not in message.strip() and "v0" in message and "v1" in message, message


def test_make_team_env_and_make_model_name_the_successor():
    for make in (make_team_env, qcp_envs.make_model):
        with pytest.raises(ValueError) as exc:
            make(OLD)
        assert one_line_naming_new(str(exc.value)) and "old version" in str(exc.value), exc.value
        assert "unknown game" not in str(exc.value)


def test_an_id_read_from_a_file_names_the_successor():
    with pytest.raises(ValueError) as exc:
        check_file_env_id(OLD, "runs.csv")
    assert one_line_naming_new(str(exc.value)) and str(exc.value).startswith("runs.csv: "), exc.value
    with pytest.raises(ValueError, match="retrain, or pass env= knowingly"):
        check_file_env_id(OLD, "agent.zip", remedy="retrain, or pass env= knowingly")
    assert check_file_env_id(NEW, "agent.zip") == NEW


def test_an_experiment_config_naming_the_old_door_is_refused(tmp_path):
    config = tmp_path / "old.yaml"
    text = (ROOT / "eval" / "experiments" / "paper.yaml").read_text()
    assert NEW in text
    config.write_text(text.replace(NEW, OLD))
    with pytest.raises(ConfigError) as exc:
        check_experiment(load_experiment(config))
    assert one_line_naming_new(str(exc.value)) and "games.door.env" in str(exc.value), exc.value


def test_train_refuses_the_old_door_in_one_line(capsys, tmp_path):
    from train.__main__ import main

    with pytest.raises(SystemExit) as exc:
        main(["--algo", "qcp", "--env", OLD, "--timesteps", "3", "--logdir", str(tmp_path)])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert one_line_naming_new(err) and f"--env {NEW}" in err, err


def test_the_old_module_is_a_stub_naming_its_successor():
    stub = importlib.import_module("qcp_envs.door_passing_v0")
    assert qcp_envs.door_passing_v0 is stub
    for name in ("env", "raw_env", "parallel_env", "team_env", "vector_env"):
        with pytest.raises(gym.error.DeprecatedEnv, match="door_passing_v1") as exc:
            getattr(stub, name)()
        assert one_line_naming_new(str(exc.value))
    assert OLD not in gym.registry  # importing it registered nothing
    assert qcp_envs.door_passing_v1.parallel_env().possible_agents == ["robot_0", "robot_1"]


# ---------------------------------------------------------------------- saved agents
@pytest.fixture(scope="module")
def door_planner(tmp_path_factory):
    from qcp_agents import QCP

    path = tmp_path_factory.mktemp("door") / "planner.zip"
    QCP("GMMPolicy", NEW, seed=0, **SMALL).learn(2).save(path)
    return path


@pytest.fixture(scope="module")
def door_learner(tmp_path_factory):
    from helpers import tiny_learner

    path = tmp_path_factory.mktemp("door") / "dqn.zip"
    tiny_learner("dqn", NEW).learn(40).save(path)
    return path


def _planner_edited(source, target, **entries):
    from test_hostile_files import planner_with

    return planner_with(source, target, lambda document: document.update(entries))


def _learner_edited(source, target, **entries):
    from test_hostile_files import learner_with

    return learner_with(source, target, **entries)


def test_a_saved_agent_records_its_game_fingerprint(door_planner, door_learner):
    import zipfile

    from qcp_agents.serialization import DOCUMENT

    with zipfile.ZipFile(door_planner) as archive:
        assert json.loads(archive.read(DOCUMENT))["game_fingerprint"] == model_digest(make_model(NEW))
    with zipfile.ZipFile(door_learner) as archive:
        assert json.loads(archive.read("data"))["bench_game_fingerprint"] == model_digest(make_model(NEW))


def test_a_saved_agent_naming_the_old_door_is_refused_naming_the_new(door_planner, door_learner, tmp_path):
    from baselines import load_agent
    from qcp_agents import QCP

    planner = _planner_edited(door_planner, tmp_path / "old_planner.zip", env_id=OLD)
    learner = _learner_edited(door_learner, tmp_path / "old_dqn.zip", bench_env_id=OLD)
    for load in (lambda: QCP.load(planner), lambda: load_agent("qcp", planner), lambda: load_agent("dqn", learner)):
        with pytest.raises(ModelFileError) as exc:
            load()
        message = str(exc.value)
        assert one_line_naming_new(message) and "retrain, or pass env= knowingly" in message, message
    assert QCP.load(planner, env=gym.make(NEW)).num_timesteps == 2  # passed knowingly
    load_agent("dqn", learner, gym.make(NEW))


def test_a_saved_agent_whose_game_changed_under_its_id_is_refused(door_planner, door_learner, tmp_path):
    from baselines import load_agent
    from qcp_agents import QCP

    planner = _planner_edited(door_planner, tmp_path / "moved.zip", game_fingerprint="0123456789ab")
    learner = _learner_edited(door_learner, tmp_path / "moved_dqn.zip", bench_game_fingerprint="0123456789ab")
    for load in (lambda: QCP.load(planner), lambda: load_agent("dqn", learner)):
        with pytest.raises(ModelFileError, match="not the game it was saved with.*0123456789ab") as exc:
            load()
        assert "\n" not in str(exc.value)
    QCP.load(planner, env=gym.make(NEW))  # the caller's env: their choice
    bad = _planner_edited(door_planner, tmp_path / "bad.zip", game_fingerprint=["not", "hex"])
    with pytest.raises(ModelFileError, match="is not a fingerprint"):
        QCP.load(bad, env=gym.make(NEW))


def test_a_saved_agent_without_a_fingerprint_still_loads(door_planner, door_learner, tmp_path):
    from baselines import load_agent
    from qcp_agents import QCP

    import zipfile

    from qcp_agents.serialization import DOCUMENT
    from test_hostile_files import planner_with

    planner = planner_with(door_planner, tmp_path / "older.zip", lambda document: document.pop("game_fingerprint"))
    with zipfile.ZipFile(planner) as archive:
        assert "game_fingerprint" not in json.loads(archive.read(DOCUMENT))
    loaded = QCP.load(planner)
    assert loaded.num_timesteps == 2
    loaded.save(tmp_path / "again.zip")  # saved again: with the fingerprint of its game
    with zipfile.ZipFile(tmp_path / "again.zip") as archive:
        assert json.loads(archive.read(DOCUMENT))["game_fingerprint"] == model_digest(make_model(NEW))
    from test_hostile_files import zip_members, write_zip

    members = zip_members(door_learner)
    data = json.loads(members["data"])
    del data["bench_game_fingerprint"]
    members["data"] = json.dumps(data).encode()
    load_agent("dqn", write_zip(tmp_path / "older_dqn.zip", members))


# ---------------------------------------------------------------------- the pins
def pin_problem(env_id: str, pin: dict, now: dict) -> str | None:
    """Why ``env_id``'s game is not its pin (None when it is)."""
    moved = sorted(key for key in pin if pin[key] != now.get(key))
    if not moved:
        return None
    version = int(re.search(r"-v(\d+)$", env_id).group(1))
    return (f"{env_id}'s game changed under the same id ({', '.join(moved)}: pinned {[pin[k] for k in moved]}, now "
            f"{[now.get(k) for k in moved]}): bump to -v{version + 1}, add a version entry, update the pin in "
            "tests/data/game_versions.json")


@pytest.mark.parametrize("env_id", list(qcp_envs.BUILTIN_GAMES))
def test_each_builtin_id_stands_for_its_pinned_game(env_id):
    pins = PINS["games"]
    assert env_id in pins, (f"{env_id} has no pin in tests/data/game_versions.json: add it with "
                            "python scripts/pin_game_versions.py")
    pin, now = pins[env_id], game_pin(env_id)
    assert set(pin) == set(now), f"{env_id}'s pin is not of the pinned fields {sorted(now)}"
    problem = pin_problem(env_id, pin, now)
    assert problem is None, problem


def test_a_game_changed_under_its_id_fails_its_pin_asking_for_a_bump():
    """The tripwire itself: the door with another default (its starts in rows 0-1) under its id."""
    test_id = "qcp/DoorPassingPinTest-v1"
    base = gym.spec(NEW)
    gym.register(test_id, entry_point=base.entry_point, max_episode_steps=base.max_episode_steps,
                 kwargs={"start_rows": 2})
    try:
        problem = pin_problem(test_id, PINS["games"][NEW], game_pin(test_id))
    finally:
        gym.registry.pop(test_id, None)
    assert problem is not None and "model_digest" in problem
    assert "bump to -v2, add a version entry, update the pin" in problem and "\n" not in problem


def test_every_pin_is_a_builtin_id():
    assert set(PINS["games"]) == set(qcp_envs.BUILTIN_GAMES)
    for old, new in PINS["retired"].items():
        assert old not in gym.registry and new in PINS["games"]


def test_an_old_out_folder_redoes_its_door_runs_and_says_why(tmp_path):
    """A run CSV made under qcp/DoorPassing-v0 is not taken as the -v1 run (its spec_hash holds the
    id): it is redone, and run_problem names both ids."""
    from eval.files import run_problem, write_run_csv
    from eval.runs import RunSpec, run_one

    spec = RunSpec("door", NEW, "vanilla-uct", 0, 1, None, None,
                   {"policy_steps": 1, "n_simulations": 1, "rollout": {"length": 1}})
    records = run_one(spec)["records"]
    write_run_csv(spec.csv_path(tmp_path), records)
    assert run_problem(spec, tmp_path) is None
    write_run_csv(spec.csv_path(tmp_path), [{**r, "env": OLD, "spec_hash": "0" * 16} for r in records])
    problem = run_problem(spec, tmp_path)
    assert OLD in problem and NEW in problem and "redone" in problem, problem
