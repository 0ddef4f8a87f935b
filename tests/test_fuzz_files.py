"""Property-based fuzzing of the loaders and the run-file checks (issue 38 item 7): real saved
planners, learner zips, training checkpoints, run CSVs with their checksum records and
experiment.json files, mutated (bytes flipped, cut short, a JSON value replaced or deleted, zip
members dropped, cut, flipped or replaced, members added). Each mutated file either loads (to the
same object, when the mutation is one the zip's CRCs or the checksum record can see) or is refused
with the package's own error naming the file, in one line, within a time and memory bound, with
no module imported (a module planted on sys.path whose name the mutations write into env ids) and
nothing written beside the file or in the working folder.

Default tier: a fixed, reproducible budget (``derandomize=True``, 25 examples per target); slow
tier (``-m slow``): 300 examples per target."""

from __future__ import annotations

import contextlib
import io
import json
import os
import pathlib
import shutil
import sys
import tempfile
import time
import tracemalloc
import zipfile
from datetime import timedelta

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import qcp_envs  # noqa: F401  (registers the games)
from qcp_agents.serialization import DOCUMENT, ModelFileError

PLANTED = "qcp_fuzz_planted_module"
SECONDS = 20.0  # a load of these small files takes well under a second; a hang or blow-up would not
PEAK_BYTES = 256 * 2**20  # what Python and numpy may allocate for one load (tracemalloc)
COMMON = dict(deadline=timedelta(seconds=60), derandomize=True, database=None,
              suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                     HealthCheck.data_too_large])
FAST = settings(max_examples=25, **COMMON)
SLOW = settings(max_examples=300, **COMMON)
SMALL = dict(policy_steps=2, n_simulations=3, rollout={"length": 2})


class Blob(bytes):
    """A saved file's bytes, shown by their size alone (in a failing example's report)."""

    def __repr__(self) -> str:
        return f"<{len(self)} bytes>"


# ---------------------------------------------------------------------- mutations
EVIL = st.sampled_from([f"{PLANTED}:Foo-v0", "this:Foo-v0", f"{PLANTED}", "qcp/DoorPassing-v1", "nowhere/X-v0",
                        "", "x" * 300, "../../escape", "/tmp/elsewhere"])
SCALARS = (st.none() | st.booleans() | st.integers(-2**70, 2**70) | st.floats(allow_nan=True, allow_infinity=True)
           | st.text(max_size=12) | EVIL)
JSON_VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=3)
                           | st.dictionaries(st.text(max_size=6), inner, max_size=3), max_leaves=8)
INDEX = st.integers(0, 2**20)
RAW = st.one_of(st.tuples(st.just("flip"), INDEX, st.integers(1, 255)),
                st.tuples(st.just("truncate"), INDEX))
MEMBER = st.one_of(st.tuples(st.just("member_flip"), INDEX, INDEX, st.integers(1, 255)),
                   st.tuples(st.just("member_cut"), INDEX, INDEX),
                   st.tuples(st.just("member_drop"), INDEX),
                   st.tuples(st.just("member_junk"), INDEX, st.binary(max_size=64)),
                   st.tuples(st.just("member_add"), st.text("abcxyz./_", min_size=1, max_size=12),
                             st.binary(max_size=64)))
JSON_EDIT = st.one_of(st.tuples(st.just("json_value"), INDEX, JSON_VALUES),
                      st.tuples(st.just("json_delete"), INDEX))
ZIP_MUTATIONS = st.one_of(RAW, MEMBER, JSON_EDIT)


def _paths(value, here=()):
    """Every place in a JSON document (a key of a mapping or an index of a list), outermost first."""
    out = []
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for key, child in items:
        out.append((*here, key))
        out.extend(_paths(child, (*here, key)))
    return out


def edit_json(text: bytes, mutation) -> bytes:
    document = json.loads(text)
    places = _paths(document)
    if not places:
        return json.dumps(mutation[-1] if mutation[0] == "json_value" else None).encode()
    place = places[mutation[1] % len(places)]
    parent = document
    for key in place[:-1]:
        parent = parent[key]
    if mutation[0] == "json_value":
        parent[place[-1]] = mutation[2]
    else:
        del parent[place[-1]]
    return json.dumps(document).encode()


def mutate_zip(data: bytes, mutation, json_member: str) -> bytes:
    """``data`` (a zip file) changed by ``mutation``; a change inside a member is written back as a
    well-formed zip (its CRC recomputed), so that the loader's own checks, not zipfile's, meet it."""
    kind = mutation[0]
    if kind == "flip":
        pos = mutation[1] % len(data)
        return data[:pos] + bytes([data[pos] ^ mutation[2]]) + data[pos + 1:]
    if kind == "truncate":
        return data[:mutation[1] % len(data)]
    with zipfile.ZipFile(io.BytesIO(data)) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    names = list(members)
    if kind.startswith("json"):
        members[json_member] = edit_json(members[json_member], mutation)
    elif kind == "member_add":
        members.setdefault(mutation[1], mutation[2])
    else:
        name = names[mutation[1] % len(names)]
        if kind == "member_flip" and members[name]:
            content = members[name]
            pos = mutation[2] % len(content)
            members[name] = content[:pos] + bytes([content[pos] ^ mutation[3]]) + content[pos + 1:]
        elif kind == "member_cut":
            members[name] = members[name][:mutation[2] % max(len(members[name]), 1)]
        elif kind == "member_drop":
            del members[name]
        elif kind == "member_junk":
            members[name] = mutation[2]
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, content in members.items():
            archive.writestr(name, content)
    return buf.getvalue()


def members_of(agent) -> dict[str, bytes]:
    """What a loaded agent saves again: two loads are the same object when these are equal."""
    buf = io.BytesIO()
    agent.save(buf)
    with zipfile.ZipFile(io.BytesIO(buf.getvalue())) as archive:
        return {name: archive.read(name) for name in archive.namelist() if name != "system_info.txt"}


# ---------------------------------------------------------------------- the bound every load keeps
@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    """A module on sys.path whose import leaves a file; the mutations write its name into env ids."""
    folder = tmp_path_factory.mktemp("planted")
    marker = folder / "the planted module ran"
    (folder / f"{PLANTED}.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    sys.path.insert(0, str(folder))
    yield marker
    sys.path.remove(str(folder))
    sys.modules.pop(PLANTED, None)


@contextlib.contextmanager
def bounded(planted: pathlib.Path, folder: pathlib.Path, name: str):
    """Runs the load with ``folder`` as the working folder and checks, after it, that it took at
    most SECONDS and PEAK_BYTES, imported no module of a file's naming, and wrote nothing there."""
    sys.modules.pop("this", None)  # the standard library's "this" prints the Zen of Python when imported
    before, cwd = sorted(os.listdir(folder)), os.getcwd()
    os.chdir(folder)
    tracemalloc.start()
    start = time.perf_counter()
    try:
        yield
    finally:
        seconds = time.perf_counter() - start
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        os.chdir(cwd)
    assert seconds < SECONDS, f"{name}: {seconds:.1f} s"
    assert peak < PEAK_BYTES, f"{name}: {peak / 2**20:.0f} MiB"
    assert not planted.exists() and PLANTED not in sys.modules and "this" not in sys.modules, "a module was imported"
    assert sorted(os.listdir(folder)) == before, f"{name}: wrote {set(os.listdir(folder)) - set(before)}"


def refused_by_name(exc: BaseException, path: pathlib.Path) -> None:
    message = str(exc)
    assert isinstance(exc, ModelFileError), f"{type(exc).__name__}: {message[:300]}"
    assert path.name in message and "\n" not in message.strip() and len(message) < 1000, message


# ---------------------------------------------------------------------- planners, learners, checkpoints
@pytest.fixture(scope="module")
def planner_bytes(tmp_path_factory):
    from qcp_agents import QCP

    path = tmp_path_factory.mktemp("planner") / "planner.zip"
    QCP("GMMPolicy", "qcp/CoopNav-3-v0", seed=0, **SMALL).learn(2).save(path)
    return Blob(path.read_bytes())


@pytest.fixture(scope="module")
def learner_bytes(tmp_path_factory):
    from helpers import tiny_learner

    path = tmp_path_factory.mktemp("learner") / "dqn.zip"
    tiny_learner("dqn", "qcp/CoopNav-3-v0").learn(40).save(path)
    return Blob(path.read_bytes())


@pytest.fixture(scope="module")
def checkpoint_bytes(tmp_path_factory):
    """A checkpoint as ``python -m train`` writes it (train.checkpoints.Checkpoints, at an iteration's end)."""
    from qcp_agents import QCP
    from train.checkpoints import Checkpoints

    folder = tmp_path_factory.mktemp("checkpoints")
    QCP("GMMPolicy", "qcp/DoorPassing-v1", seed=1, **SMALL).learn(4, callback=Checkpoints(2, folder, "qcp"))
    return Blob((folder / "qcp_4_steps.zip").read_bytes())


def _check_model(planted, tmp_path_factory, data: bytes, mutation, json_member: str, load, expected) -> None:
    folder = pathlib.Path(tempfile.mkdtemp(dir=tmp_path_factory.getbasetemp()))
    path = folder / "model.zip"
    path.write_bytes(mutate_zip(data, mutation, json_member))
    outcome = None
    with bounded(planted, folder, path.name):
        try:
            outcome = load(path)
        except Exception as exc:  # noqa: BLE001 - which error it is, is what is checked
            outcome = exc
    if isinstance(outcome, BaseException):
        refused_by_name(outcome, path)
    elif mutation[0] in ("flip", "truncate"):  # the zip's CRCs see a changed member: it loads only unchanged
        assert members_of(outcome) == expected, mutation
    shutil.rmtree(folder)


def _load_planner(path):
    from qcp_agents import QCP

    return QCP.load(path)


def _load_learner(path):
    from baselines import load_agent

    return load_agent("dqn", path)


def _load_checkpoint(path):
    from baselines import load_agent

    return load_agent("qcp", path)


@pytest.fixture(scope="module")
def planner_expected(planner_bytes, tmp_path_factory):
    path = tmp_path_factory.mktemp("expected") / "planner.zip"
    path.write_bytes(planner_bytes)
    return members_of(_load_planner(path))


@pytest.fixture(scope="module")
def learner_expected(learner_bytes, tmp_path_factory):
    path = tmp_path_factory.mktemp("expected") / "dqn.zip"
    path.write_bytes(learner_bytes)
    return members_of(_load_learner(path))


@pytest.fixture(scope="module")
def checkpoint_expected(checkpoint_bytes, tmp_path_factory):
    path = tmp_path_factory.mktemp("expected") / "ckpt.zip"
    path.write_bytes(checkpoint_bytes)
    return members_of(_load_checkpoint(path))


@FAST
@given(mutation=ZIP_MUTATIONS)
def test_fuzz_saved_planner(planted, tmp_path_factory, planner_bytes, planner_expected, mutation):
    _check_model(planted, tmp_path_factory, planner_bytes, mutation, DOCUMENT, _load_planner, planner_expected)


@pytest.mark.slow
@SLOW
@given(mutation=ZIP_MUTATIONS)
def test_fuzz_saved_planner_slow(planted, tmp_path_factory, planner_bytes, planner_expected, mutation):
    _check_model(planted, tmp_path_factory, planner_bytes, mutation, DOCUMENT, _load_planner, planner_expected)


@FAST
@given(mutation=ZIP_MUTATIONS)
def test_fuzz_learner_zip(planted, tmp_path_factory, learner_bytes, learner_expected, mutation):
    _check_model(planted, tmp_path_factory, learner_bytes, mutation, "data", _load_learner, learner_expected)


@pytest.mark.slow
@SLOW
@given(mutation=ZIP_MUTATIONS)
def test_fuzz_learner_zip_slow(planted, tmp_path_factory, learner_bytes, learner_expected, mutation):
    _check_model(planted, tmp_path_factory, learner_bytes, mutation, "data", _load_learner, learner_expected)


@FAST
@given(mutation=ZIP_MUTATIONS)
def test_fuzz_training_checkpoint(planted, tmp_path_factory, checkpoint_bytes, checkpoint_expected, mutation):
    _check_model(planted, tmp_path_factory, checkpoint_bytes, mutation, DOCUMENT, _load_checkpoint,
                 checkpoint_expected)


@pytest.mark.slow
@SLOW
@given(mutation=ZIP_MUTATIONS)
def test_fuzz_training_checkpoint_slow(planted, tmp_path_factory, checkpoint_bytes, checkpoint_expected, mutation):
    _check_model(planted, tmp_path_factory, checkpoint_bytes, mutation, DOCUMENT, _load_checkpoint,
                 checkpoint_expected)


# ---------------------------------------------------------------------- run CSVs and their records
@pytest.fixture(scope="module")
def one_run(tmp_path_factory):
    """A tiny real run (vanilla-uct on DoorPassing, 3 iterations): its CSV and checksum record."""
    from eval.files import checksum_path, write_run_csv
    from eval.runs import RunSpec, run_one

    out = tmp_path_factory.mktemp("run")
    spec = RunSpec("door", "qcp/DoorPassing-v1", "vanilla-uct", 0, 3, None, None,
                   {"policy_steps": 1, "n_simulations": 1, "rollout": {"length": 1}})
    path = spec.csv_path(out)
    write_run_csv(path, run_one(spec)["records"])
    return spec, path.relative_to(out), Blob(path.read_bytes()), Blob(checksum_path(path).read_bytes())


def _text_mutation(alphabet: str = ""):
    return st.one_of(st.tuples(st.just("flip"), INDEX, st.integers(1, 255)),
                     st.tuples(st.just("truncate"), INDEX),
                     st.tuples(st.just("insert"), INDEX, st.binary(min_size=1, max_size=16)),
                     st.tuples(st.just("cell"), INDEX, st.sampled_from(["", "nan", "inf", "-1", "1e400", "x", "0",
                                                                        "2", "3", "99999999999999999999"])),
                     st.tuples(st.just("delete_file")))


def mutate_text(data: bytes, mutation) -> bytes | None:
    kind = mutation[0]
    if kind == "delete_file":
        return None
    if kind == "cell":  # one comma-separated cell of one line replaced
        lines = data.split(b"\n")
        i = mutation[1] % len(lines)
        cells = lines[i].split(b",")
        cells[(mutation[1] // len(lines)) % len(cells)] = mutation[2].encode()
        lines[i] = b",".join(cells)
        return b"\n".join(lines)
    pos = mutation[1] % max(len(data), 1)
    if kind == "flip" and data:
        return data[:pos] + bytes([data[pos] ^ mutation[2]]) + data[pos + 1:]
    if kind == "truncate":
        return data[:pos]
    return data[:pos] + mutation[2] + data[pos:]  # insert


RUN_MUTATIONS = st.tuples(st.sampled_from(["csv", "record", "csv with its record rewritten"]), _text_mutation())


def _check_run(planted, tmp_path_factory, capsys, one_run, mutation) -> None:
    import hashlib

    from eval.files import checksum_path, run_problem
    from eval.sweep import combine

    spec, relative, csv, record = one_run
    which, change = mutation
    out = pathlib.Path(tempfile.mkdtemp(dir=tmp_path_factory.getbasetemp()))
    path = out / relative
    path.parent.mkdir(parents=True)
    new_csv = mutate_text(csv, change) if which != "record" else csv
    new_record = mutate_text(record, change) if which == "record" else record
    if which == "csv with its record rewritten" and new_csv is not None:  # consistent with itself, not the spec
        rows = max(len(new_csv.splitlines()) - 1, 0)
        new_record = f"{hashlib.sha256(new_csv).hexdigest()}  {rows}\n".encode()
    for target, content in ((path, new_csv), (checksum_path(path), new_record)):
        if content is not None:
            target.write_bytes(content)
    capsys.readouterr()
    with bounded(planted, path.parent, path.name):
        problem = run_problem(spec, out)
        try:
            frame = combine([spec], out)
        except RuntimeError as exc:  # the sweep's own error when no run counts
            assert problem is not None and "no run CSVs under" in str(exc), (problem, exc)
            frame = ()
    if problem is None:  # counted: the CSV is the one its record names, and that is its spec's run
        assert new_csv is not None and (new_csv == csv or which == "csv with its record rewritten"), mutation
        assert len(frame) > 0
    else:
        assert problem == "missing" and new_csv is None or str(path) in problem, problem
        assert "\n" not in problem and len(problem) < 1000, problem
        assert len(frame) == 0  # left out of metrics.csv, so of results.csv
    shutil.rmtree(out)


@FAST
@given(mutation=RUN_MUTATIONS)
def test_fuzz_run_csv_and_its_record(planted, tmp_path_factory, capsys, one_run, mutation):
    _check_run(planted, tmp_path_factory, capsys, one_run, mutation)


@pytest.mark.slow
@SLOW
@given(mutation=RUN_MUTATIONS)
def test_fuzz_run_csv_and_its_record_slow(planted, tmp_path_factory, capsys, one_run, mutation):
    _check_run(planted, tmp_path_factory, capsys, one_run, mutation)


# ---------------------------------------------------------------------- experiment.json
@pytest.fixture(scope="module")
def experiment_bytes():
    from eval.configs import load_experiment

    config = load_experiment(quick=True)
    return Blob(json.dumps({"config": config, "algorithms": config["algorithms"], "quick": True}).encode())


EXPERIMENT_MUTATIONS = st.one_of(JSON_EDIT, st.tuples(st.just("bytes"), _text_mutation()))


def _check_experiment(planted, tmp_path_factory, capsys, experiment_bytes, mutation) -> None:
    from eval.__main__ import main

    base = pathlib.Path(tempfile.mkdtemp(dir=tmp_path_factory.getbasetemp()))
    out, cwd = base / "out", base / "cwd"
    out.mkdir()
    cwd.mkdir()
    data = edit_json(experiment_bytes, mutation) if mutation[0].startswith("json") \
        else mutate_text(experiment_bytes, mutation[1])
    if data is not None:
        (out / "experiment.json").write_bytes(data)
    capsys.readouterr()
    with bounded(planted, cwd, "experiment.json"):  # what report writes goes in --out, nowhere else
        try:
            code = main(["report", "--out", str(out)])
        except SystemExit as exc:
            code = exc.code
    err = capsys.readouterr().err
    assert code == 2, (code, err[-500:])  # no runs in the folder: refused, by the record or for its missing runs
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith(("note:", "usage:"))]
    assert "Traceback" not in err and len(lines) == 1 and len(lines[0]) < 1500, err[-2000:]
    assert str(out) in lines[0], lines[0]
    assert sorted(os.listdir(base)) == ["cwd", "out"]
    shutil.rmtree(base, ignore_errors=True)


@FAST
@given(mutation=EXPERIMENT_MUTATIONS)
def test_fuzz_experiment_json(planted, tmp_path_factory, capsys, experiment_bytes, mutation):
    _check_experiment(planted, tmp_path_factory, capsys, experiment_bytes, mutation)


@pytest.mark.slow
@SLOW
@given(mutation=EXPERIMENT_MUTATIONS)
def test_fuzz_experiment_json_slow(planted, tmp_path_factory, capsys, experiment_bytes, mutation):
    _check_experiment(planted, tmp_path_factory, capsys, experiment_bytes, mutation)
