"""Hostile and damaged files (issue 38): a file the package loads imports no module, is read
within stated bounds, has its settings checked by the constructor's own checks, and is refused
with one error that names it; a run CSV that does not verify is redone or left out, by name.
Each test is one failure of the audit in issue 38 (its "Why")."""

from __future__ import annotations

import io
import json
import math
import pathlib
import re
import sys
import time
import zipfile

import gymnasium as gym
import numpy as np
import pytest

import qcp_envs  # noqa: F401  (registers the games)
from baselines import load_agent
from qcp_agents import QCP
from qcp_agents.serialization import ARRAYS, DOCUMENT, MAX_JSON_BYTES, MAX_JSON_DEPTH, ModelFileError

SMALL = dict(policy_steps=2, n_simulations=3, rollout={"length": 2})
PLANTED = "qcp_planted_game_module"


# ---------------------------------------------------------------------- helpers
@pytest.fixture(scope="module")
def planner_file(tmp_path_factory):
    """A real saved planner (2 timesteps of QCP on CoopNav)."""
    path = tmp_path_factory.mktemp("planner") / "good.zip"
    QCP("GMMPolicy", "qcp/CoopNav-3-v0", seed=0, **SMALL).learn(2).save(path)
    return path


@pytest.fixture(scope="module")
def learner_file(tmp_path_factory):
    """A real saved SB3 learner (DQN, 40 timesteps)."""
    from helpers import tiny_learner

    path = tmp_path_factory.mktemp("learner") / "dqn.zip"
    tiny_learner("dqn", "qcp/CoopNav-3-v0").learn(40).save(path)
    return path


def zip_members(path: pathlib.Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as archive:
        return {name: archive.read(name) for name in archive.namelist()}


def write_zip(path: pathlib.Path, members: dict[str, bytes], compression=zipfile.ZIP_STORED) -> pathlib.Path:
    with zipfile.ZipFile(path, "w", compression) as archive:
        for name, content in members.items():
            archive.writestr(name, content)
    return path


def planner_with(source: pathlib.Path, target: pathlib.Path, edit) -> pathlib.Path:
    """``source`` with its JSON document changed by ``edit(document)`` (in place)."""
    members = zip_members(source)
    document = json.loads(members[DOCUMENT])
    edit(document)
    members[DOCUMENT] = json.dumps(document).encode()
    return write_zip(target, members)


def learner_with(source: pathlib.Path, target: pathlib.Path, **entries) -> pathlib.Path:
    members = zip_members(source)
    data = json.loads(members["data"])
    data.update(entries)
    members["data"] = json.dumps(data).encode()
    return write_zip(target, members)


def one_line(message: str) -> bool:
    return "\n" not in message.strip() and "Traceback" not in message


@pytest.fixture
def planted(tmp_path, monkeypatch):
    """A module ``qcp_planted_game_module`` in the current folder and on sys.path whose import
    creates the file this returns: if it appears, a loader imported the module a file named."""
    folder = tmp_path / "here"
    folder.mkdir()
    marker = tmp_path / "the planted module ran"
    (folder / f"{PLANTED}.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    monkeypatch.syspath_prepend(str(folder))
    monkeypatch.chdir(folder)
    sys.modules.pop(PLANTED, None)
    sys.modules.pop("this", None)  # the standard library's: printing the Zen of Python is its import
    yield marker
    sys.modules.pop(PLANTED, None)


def imported(marker: pathlib.Path, module: str) -> bool:
    return marker.exists() or module in sys.modules


EVIL_IDS = [f"{PLANTED}:Foo-v0", "this:Foo-v0"]


# ---------------------------------------------------------------------- 1. no import from data
@pytest.mark.parametrize("env_id", EVIL_IDS, ids=["planted", "stdlib"])
def test_a_planner_file_naming_module_id_imports_nothing(planted, planner_file, tmp_path, env_id):
    module = env_id.partition(":")[0]
    path = planner_with(planner_file, tmp_path / "evil.zip", lambda d: d.update(env_id=env_id))
    agent = QCP("GMMPolicy", "qcp/CoopNav-3-v0", seed=0, **SMALL)
    attempts = {"QCP.load": lambda: QCP.load(path), "load_agent": lambda: load_agent("qcp", path),
                "set_parameters": lambda: agent.set_parameters(path),
                "QCP.load(stream)": lambda: QCP.load(io.BytesIO(path.read_bytes()))}
    for what, attempt in attempts.items():
        with pytest.raises(ValueError) as info:
            attempt()
        assert not imported(planted, module), f"{what} imported {module}"
        named = "BytesIO" if "stream" in what else r"evil\.zip"  # a stream is named as it names itself
        assert isinstance(info.value, ModelFileError) and one_line(str(info.value)), what
        assert re.search(rf"{named}.*MODULE:ID form, which imports MODULE", str(info.value)), what
    # with env= the file's id is not used at all: it loads
    assert QCP.load(path, env=gym.make("qcp/CoopNav-3-v0")).num_timesteps == 2
    assert not imported(planted, module)


def test_a_planner_file_naming_an_unregistered_id_is_refused_by_name(planner_file, tmp_path):
    path = planner_with(planner_file, tmp_path / "unknown.zip", lambda d: d.update(env_id="nowhere/Foo-v0"))
    with pytest.raises(ModelFileError, match=r"unknown\.zip.*'nowhere/Foo-v0' is not registered in this process"):
        QCP.load(path)


@pytest.mark.parametrize("env_id", EVIL_IDS, ids=["planted", "stdlib"])
def test_a_learner_file_naming_module_id_imports_nothing(planted, learner_file, tmp_path, env_id):
    module = env_id.partition(":")[0]
    path = learner_with(learner_file, tmp_path / "evil.zip", bench_env_id=env_id)
    with pytest.raises(ValueError) as info:
        load_agent("dqn", path)
    assert not imported(planted, module)
    assert isinstance(info.value, ModelFileError) and re.search(r"evil\.zip.*MODULE:ID form", str(info.value))


def _experiment_folder(folder: pathlib.Path, edit) -> pathlib.Path:
    from eval.configs import load_experiment

    config = load_experiment(quick=True)
    edit(config)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "experiment.json").write_text(json.dumps({"config": config, "algorithms": config["algorithms"]}))
    return folder


def eval_main(args, capsys) -> tuple[int, str]:
    from eval.__main__ import main

    try:
        code = main(args)
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr().err


@pytest.mark.parametrize("env_id", EVIL_IDS, ids=["planted", "stdlib"])
def test_eval_report_over_an_experiment_naming_module_id_imports_nothing(planted, two_runs, tmp_path, capsys, env_id):
    module = env_id.partition(":")[0]
    out = _experiment_folder(tmp_path / "results", lambda c: c["games"]["door"].update(env=env_id))
    import shutil

    from eval.files import checksum_path

    source = two_runs[1][0].csv_path(two_runs[0])
    (out / "runs" / "door" / "qcp").mkdir(parents=True)
    for seed in (100, 101):  # a whole run CSV for the report to read (and check against its spec)
        shutil.copy(source, out / "runs" / "door" / "qcp" / f"seed{seed}.csv")
        shutil.copy(checksum_path(source), checksum_path(out / "runs" / "door" / "qcp" / f"seed{seed}.csv"))
    code, err = eval_main(["report", "--out", str(out)], capsys)
    assert not imported(planted, module)
    assert code == 2 and "experiment.json" in err and "MODULE:ID form" in err, err
    assert err.strip().splitlines()[-1].count("error:") == 1 and "Traceback" not in err


def test_module_id_is_accepted_from_the_caller(planted):
    """From code (import_game_module) or the command line (--env, --set games.G.env) MODULE:ID imports MODULE."""
    from qcp_envs.registration import check_file_env_id, import_game_module

    assert import_game_module(f"{PLANTED}:Foo-v0") == "Foo-v0" and planted.exists()
    with pytest.raises(ValueError, match="its game id 'x:Foo-v0' has the MODULE:ID form"):
        check_file_env_id("x:Foo-v0", "a file")


# ---------------------------------------------------------------------- 3. loaded settings checked
BAD_PLANNER_SETTINGS = {
    "policy_steps=-3": (lambda a: a.update(policy_steps=-3), "policy_steps"),
    "policy_steps='3'": (lambda a: a.update(policy_steps="3"), "policy_steps"),
    "gamma=NaN": (lambda a: (a.update(gamma=math.nan), a["search_kwargs"].update(gamma=math.nan)), "gamma"),
    "alpha=inf": (lambda a: a.update(alpha=math.inf), "alpha"),
    "n_simulations=0": (lambda a: a["search_kwargs"].update(n_simulations=0), "n_simulations"),
    "iteration=-1": (lambda a: a.update(iteration=-1), "iteration"),
    "iteration=10**30": (lambda a: a.update(iteration=10**30), None),
}


@pytest.mark.parametrize("case", list(BAD_PLANNER_SETTINGS))
def test_a_planner_files_settings_pass_the_constructors_checks(planner_file, tmp_path, case):
    edit, named = BAD_PLANNER_SETTINGS[case]
    path = planner_with(planner_file, tmp_path / "bad.zip", lambda d: edit(d["attributes"]))
    started = time.perf_counter()
    try:
        agent = QCP.load(path)
    except ModelFileError as exc:
        assert "bad.zip" in str(exc) and one_line(str(exc))
        assert named is None or named in str(exc), str(exc)
    else:  # a huge counter may load as the number it is, and then learns as the constructor's would
        assert case == "iteration=10**30"
        agent.learn(2, reset_num_timesteps=False)
    assert time.perf_counter() - started < 60


def test_a_planner_files_tensorboard_folder_is_not_where_learn_writes(planner_file, tmp_path):
    elsewhere = tmp_path / "outside"
    path = planner_with(planner_file, tmp_path / "tb.zip",
                        lambda d: d["attributes"].update(tensorboard_log=str(elsewhere)))
    agent = QCP.load(path)
    assert agent.tensorboard_log is None
    agent.learn(2, reset_num_timesteps=False)
    assert not elsewhere.exists()
    mine = tmp_path / "mine"
    assert QCP.load(path, tensorboard_log=str(mine)).tensorboard_log == str(mine)


@pytest.mark.parametrize("entries", [{"gamma": math.nan}, {"learning_rate": -1.0}, {"num_timesteps": -5},
                                     {"batch_size": "32"}], ids=["gamma=NaN", "lr<0", "timesteps<0", "batch=str"])
def test_a_learner_files_settings_pass_the_factorys_checks(learner_file, tmp_path, entries):
    path = learner_with(learner_file, tmp_path / "bad.zip", **entries)
    with pytest.raises(ModelFileError, match=r"bad\.zip.*a saved setting is refused") as info:
        load_agent("dqn", path, "qcp/CoopNav-3-v0")
    assert next(iter(entries)) in str(info.value) and one_line(str(info.value))


def test_a_learner_files_tensorboard_folder_is_not_where_learn_writes(learner_file, tmp_path):
    elsewhere = tmp_path / "outside"
    path = learner_with(learner_file, tmp_path / "tb.zip", tensorboard_log=str(elsewhere))
    agent = load_agent("dqn", path, "qcp/CoopNav-3-v0")
    assert agent.tensorboard_log is None
    agent.learn(20, reset_num_timesteps=False)
    assert not elsewhere.exists()


# ---------------------------------------------------------------------- 2. bounded reads
def _npy_header_only(shape, dtype="<f8") -> bytes:
    """An .npy whose header declares ``shape`` and that holds 16 bytes of data."""
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(buffer, {"descr": dtype, "fortran_order": False, "shape": shape})
    return buffer.getvalue() + bytes(16)


def test_an_npz_declaring_a_huge_array_is_refused_before_allocating(planner_file, tmp_path):
    import tracemalloc

    members = zip_members(planner_file)
    with zipfile.ZipFile(io.BytesIO(members[ARRAYS])) as inner:
        arrays = {name: inner.read(name) for name in inner.namelist()}
    first = next(iter(arrays))
    arrays[first] = _npy_header_only((3 * 2**30 // 8,))  # 3 GiB declared, 16 bytes held
    buffer = io.BytesIO()
    write_zip(buffer, arrays, zipfile.ZIP_DEFLATED)
    members[ARRAYS] = buffer.getvalue()
    path = write_zip(tmp_path / "huge.zip", members)
    assert path.stat().st_size < 100_000
    tracemalloc.start()
    try:
        with pytest.raises(ModelFileError, match=r"huge\.zip.*header declares 3,221,225,472 bytes") as info:
            QCP.load(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50 * 2**20 and one_line(str(info.value))


def test_a_json_member_that_unpacks_past_its_limit_is_refused_unread(planner_file, tmp_path):
    members = zip_members(planner_file)
    members[DOCUMENT] = b" " * (MAX_JSON_BYTES + 1) + members[DOCUMENT]  # whitespace: valid JSON, 64 MiB of it
    path = write_zip(tmp_path / "blank.zip", members, zipfile.ZIP_DEFLATED)
    assert path.stat().st_size < 2 * 2**20
    with pytest.raises(ModelFileError, match=rf"blank\.zip.*unpacks to .* over the limit of {MAX_JSON_BYTES:,}"):
        QCP.load(path)


@pytest.mark.parametrize("depth", [MAX_JSON_DEPTH + 5, 100_000])
def test_deeply_nested_json_is_one_error_naming_the_file(planner_file, learner_file, tmp_path, capsys, depth):
    deep = "[" * depth + "]" * depth
    members = zip_members(planner_file)
    document = json.loads(members[DOCUMENT])
    document["history"] = "@DEEP@"
    members[DOCUMENT] = json.dumps(document).replace('"@DEEP@"', deep).encode()
    path = write_zip(tmp_path / "deep.zip", members)
    with pytest.raises(ModelFileError, match=rf"deep\.zip.*nested deeper than the limit of {MAX_JSON_DEPTH}"):
        QCP.load(path)
    members = zip_members(learner_file)
    members["data"] = members["data"].replace(b"{", b'{"deep": ' + deep.encode() + b", ", 1)
    path = write_zip(tmp_path / "deep_learner.zip", members)
    with pytest.raises(ModelFileError, match=r"deep_learner\.zip.*nested deeper"):
        load_agent("dqn", path, "qcp/CoopNav-3-v0")
    out = tmp_path / "results"
    out.mkdir()
    (out / "experiment.json").write_text('{"config": ' + deep + ', "algorithms": []}')
    code, err = eval_main(["report", "--out", str(out)], capsys)
    assert code == 2 and "experiment.json" in err and "nested deeper" in err and "Traceback" not in err, err


def test_a_yaml_alias_bomb_is_refused_quickly_with_a_short_message(tmp_path, capsys):
    from eval.configs import ConfigError, load_config

    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    for i in range(1, 10):
        lines.append(f"a{i}: &a{i} [{', '.join([f'*a{i - 1}'] * 9)}]")
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("\n".join(lines) + "\n")
    assert bomb.stat().st_size < 1000
    started = time.perf_counter()
    with pytest.raises(ConfigError, match=r"bomb\.yaml.*over 100,000 values") as info:
        load_config(bomb)
    assert time.perf_counter() - started < 5 and len(str(info.value)) < 300
    # through the command line: one line, quickly
    started = time.perf_counter()
    code, err = eval_main(["paper", "--config", str(bomb), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and "bomb.yaml" in err and len(err) < 2000 and time.perf_counter() - started < 10, err
    big = tmp_path / "big.yaml"
    big.write_text("games: {}\n" + "#" * (2**20 + 1) + "\n")
    with pytest.raises(ConfigError, match=r"big\.yaml.*over the limit of 1,048,576 bytes"):
        load_config(big)


# ---------------------------------------------------------------------- malformed fields: one error naming the file
MALFORMED = {
    "attributes=[]": lambda d: d.update(attributes=[]),
    "action_nvec=10**30": lambda d: d.update(action_nvec=[10**30] * len(d["action_nvec"])),
    "action_nvec='x'": lambda d: d.update(action_nvec="x"),
    "observation_space=3": lambda d: d.update(observation_space=3),
    "datasets=5": lambda d: d.update(datasets=5),
    "class=[]": lambda d: d.update({"class": []}),
    "format=None": lambda d: d.update(format=None),
    "history=string": lambda d: d["attributes"].update(history="x" * 10_000),
    "search_kwargs=1": lambda d: d["attributes"].update(search_kwargs=1),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_a_malformed_planner_field_is_one_error_naming_the_file(planner_file, tmp_path, case):
    path = planner_with(planner_file, tmp_path / "malformed.zip", MALFORMED[case])
    with pytest.raises(ModelFileError, match=r"malformed\.zip") as info:
        QCP.load(path)
    assert one_line(str(info.value)) and len(str(info.value)) < 600, str(info.value)


# ---------------------------------------------------------------------- 4. run files verify or are redone
@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """Two tiny real runs (vanilla-uct on DoorPassing, 3 iterations), their CSVs and checksum records."""
    from eval.files import write_run_csv
    from eval.runs import RunSpec, run_one

    out = tmp_path_factory.mktemp("runs")
    specs = [RunSpec("door", "qcp/DoorPassing-v1", "vanilla-uct", seed, 3, None, None,
                     {"policy_steps": 1, "n_simulations": 1, "rollout": {"length": 1}}) for seed in (0, 1)]
    for spec in specs:
        write_run_csv(spec.csv_path(out), run_one(spec)["records"])
    return out, specs


@pytest.fixture
def runs(two_runs, tmp_path):
    import shutil

    out, specs = two_runs
    shutil.copytree(out, tmp_path / "out")
    return tmp_path / "out", specs


def test_a_run_csv_without_its_checksum_record_is_redone_and_left_out(runs, capsys):
    from eval.files import checksum_path, run_problem
    from eval.sweep import combine

    out, (spec, other) = runs
    assert run_problem(spec, out) is None
    path = spec.csv_path(out)
    checksum_path(path).unlink()
    path.write_text(path.read_text().replace(",1,1,", ",1,7,", 1))  # altered numbers, no record to tell
    assert "no checksum record" in run_problem(spec, out) and str(path) in run_problem(spec, out)
    frame = combine([spec, other], out)
    assert set(frame["seed"]) == {other.seed}  # left out of metrics.csv, so of results.csv
    err = capsys.readouterr().err
    assert f"left out of the report: {path}: no checksum record" in err


def test_a_checksum_records_row_count_is_checked(runs):
    from eval.files import checksum_path, run_problem

    out, (spec, _) = runs
    record = checksum_path(spec.csv_path(out))
    digest, rows = record.read_text().split()
    record.write_text(f"{digest}  {int(rows) + 1}\n")
    assert "it has 3 rows, its checksum record says 4" in run_problem(spec, out)
    record.write_text(f"{digest}  many\n")
    assert "checksum record seed0.csv.sha256 is damaged" in run_problem(spec, out) or "damaged" in run_problem(spec, out)


def test_a_run_cut_short_with_its_iteration_count_rewritten_is_redone(runs):
    """Rows cut to 2 of 3, ``n_iterations`` (and the budget) rewritten to 2, the checksum record
    rewritten to match: the file is consistent with itself, but not with its spec."""
    import hashlib

    from eval.files import checksum_path, run_problem

    out, (spec, _) = runs
    path = spec.csv_path(out)
    lines = path.read_text().splitlines(keepends=True)
    kept = [lines[0]] + [line.rsplit(",", 2)[0] + ",2,2\n" for line in lines[1:3]]
    text = "".join(kept)
    path.write_text(text)
    checksum_path(path).write_text(f"{hashlib.sha256(text.encode()).hexdigest()}  2\n")
    problem = run_problem(spec, out)
    assert problem is not None and str(path) in problem and "spec" in problem, problem
