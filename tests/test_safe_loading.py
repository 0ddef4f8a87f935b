"""No code runs from a loaded file: a payload that runs when unpickled (it creates a marker file)
is planted in every way the package loads a model (QCP.load, load_agent for planners and SB3
learners, set_parameters, train --resume), and the marker must never appear. Each test first
shows the payload is live: plain ``pickle.loads`` does create the marker."""

from __future__ import annotations

import base64
import io
import json
import os
import pathlib
import pickle
import subprocess
import sys
import zipfile

import gymnasium as gym
import numpy as np
import pytest

import qcp_envs  # noqa: F401
from baselines import load_agent, make_agent
from qcp_agents import QCP
from qcp_agents.serialization import ARRAYS, DOCUMENT, ModelFileError

REPO = pathlib.Path(__file__).resolve().parent.parent
SMALL = dict(policy_steps=2, n_simulations=3, rollout={"length": 2})


class _Payload:
    """Unpickling this calls ``open(marker, "w")``: the file appears if, and only if, it ran."""

    def __init__(self, marker: pathlib.Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def live_payload(marker: pathlib.Path) -> bytes:
    payload = pickle.dumps(_Payload(marker))
    pickle.loads(payload).close()  # proof that it runs when unpickled
    assert marker.exists()
    marker.unlink()
    return payload


def sb3_zip_with(source: pathlib.Path, target: pathlib.Path, **entries: bytes) -> pathlib.Path:
    """``source`` (an SB3-style zip) with pickled ``entries`` planted in its ``data``."""
    with zipfile.ZipFile(source) as archive:
        files = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(files["data"])
    for key, payload in entries.items():
        data[key] = {":type:": "<class 'object'>", ":serialized:": base64.b64encode(payload).decode()}
    files["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(target, "w") as archive:
        for name, content in files.items():
            archive.writestr(name, content)
    return target


def old_planner_zip(target: pathlib.Path, payload: bytes) -> pathlib.Path:
    """What a planner saved until 2026-12-17 looked like (SB3's zip, a pickled policy), with a payload."""
    data = {"_format": "qcp-bench/uct-planner/1",
            "policy_class": {":type:": "<class 'abc.ABCMeta'>", ":serialized:": base64.b64encode(payload).decode()}}
    with zipfile.ZipFile(target, "w") as archive:
        archive.writestr("data", json.dumps(data))
    return target


def test_planner_files_of_the_pickling_format_are_refused_unopened(tmp_path):
    marker = tmp_path / "ran"
    planted = old_planner_zip(tmp_path / "planted.zip", live_payload(marker))
    env = gym.make("qcp/CoopNav-3-v0")
    agent = QCP("GMMPolicy", env, seed=0, **SMALL)
    attempts = [lambda: QCP.load(planted, env=env), lambda: QCP.load(planted),
                lambda: load_agent("qcp", planted, env), lambda: load_agent("vanilla-uct", planted, env),
                lambda: agent.set_parameters(planted), lambda: QCP.load(io.BytesIO(planted.read_bytes()), env=env)]
    for attempt in attempts:
        with pytest.raises(ValueError, match="no longer unpickles model files"):
            attempt()
    assert not marker.exists(), "a loader unpickled the planted file"


def test_a_planner_file_with_an_object_array_or_an_unknown_class_is_refused(tmp_path):
    marker = tmp_path / "ran"
    payload = live_payload(marker)
    good = tmp_path / "good.zip"
    QCP("GMMPolicy", "qcp/CoopNav-3-v0", seed=0, **SMALL).learn(2).save(good)
    with zipfile.ZipFile(good) as archive:
        document, arrays = json.loads(archive.read(DOCUMENT)), archive.read(ARRAYS)
    # an object array whose element is the payload: np.save pickles it, np.load must not
    evil = np.empty(1, dtype=object)
    evil[0] = _Payload(marker)
    buffer = io.BytesIO()
    np.savez(buffer, a0=evil, **{k: v for k, v in np.load(io.BytesIO(arrays)).items() if k != "a0"})
    marker.unlink(missing_ok=True)  # np.savez pickled, not unpickled: nothing ran yet
    with zipfile.ZipFile(tmp_path / "object_array.zip", "w") as archive:
        archive.writestr(DOCUMENT, json.dumps(document))
        archive.writestr(ARRAYS, buffer.getvalue())
    with pytest.raises(ModelFileError, match="object_array.zip.*arrays are damaged or hold Python objects"):
        QCP.load(tmp_path / "object_array.zip")
    assert not marker.exists()
    # a document that names a class the package does not load as data
    document["q_functions"] = {"__dataclass__": "os._wrap_close", "fields": {}}
    with zipfile.ZipFile(tmp_path / "unknown_class.zip", "w") as archive:
        archive.writestr(DOCUMENT, json.dumps(document))
        archive.writestr(ARRAYS, arrays)
    with pytest.raises(ValueError, match="'os._wrap_close', which is not data"):
        QCP.load(tmp_path / "unknown_class.zip")
    assert payload and not marker.exists()


@pytest.mark.parametrize("name", ["dqn", "ppo"])
def test_learner_files_are_read_without_unpickling(tmp_path, name):
    marker = tmp_path / "ran"
    payload = live_payload(marker)
    agent = make_agent(name, "qcp/CoopNav-3-v0", seed=0, **({"learning_starts": 10} if name == "dqn" else {}))
    agent.learn(40)
    agent.save(tmp_path / "good.zip")
    # a payload where SB3 keeps a pickled space: rebuilt from the env, never decoded
    replaced = sb3_zip_with(tmp_path / "good.zip", tmp_path / "replaced.zip", observation_space=payload,
                            _last_obs=payload)
    loaded = load_agent(name, replaced, "qcp/CoopNav-3-v0")
    assert loaded.num_timesteps == agent.num_timesteps and not marker.exists()
    obs = np.zeros((2, 12), dtype=np.float32)
    assert (loaded.predict_joint(obs) == agent.predict_joint(obs)).all()
    # a payload under a name SB3 would unpickle and the package cannot rebuild: refused by name
    unknown = sb3_zip_with(tmp_path / "good.zip", tmp_path / "unknown.zip", my_hook=payload)
    with pytest.raises(ValueError, match="'my_hook' holds a pickled Python object"):
        load_agent(name, unknown, "qcp/CoopNav-3-v0")
    # a stock SB3 file (no format tag): refused before anything is read from it
    from stable_baselines3 import DQN

    DQN("MlpPolicy", "CartPole-v1", learning_starts=0, buffer_size=100).save(tmp_path / "stock.zip")
    stock = sb3_zip_with(tmp_path / "stock.zip", tmp_path / "stock_planted.zip", policy_class=payload)
    with pytest.raises(ValueError, match="no qcp-bench learner format tag"):
        load_agent(name, stock, "qcp/CoopNav-3-v0")
    assert not marker.exists(), "a loader unpickled the planted file"


@pytest.mark.slow
def test_train_resume_never_unpickles_a_planted_checkpoint(tmp_path):
    marker = tmp_path / "ran"
    payload = live_payload(marker)
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
    args = [sys.executable, "-m", "train", "--algo", "qcp", "--env", "qcp/CoopNav-3-v0", "--seed", "1",
            "--logdir", str(tmp_path / "runs"), "--checkpoint-freq", "2", "--no-progress",
            "--set", "policy_steps=2", "--set", "n_simulations=3", "--set", "rollout.length=2"]
    done = subprocess.run([*args, "--timesteps", "4"], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    run = tmp_path / "runs" / "qcp_CoopNav-3-v0_s1"
    newest = max((run / "checkpoints").glob("*_steps.zip"), key=lambda p: int(p.stem.split("_")[-2]))
    old_planner_zip(newest, payload)  # the checkpoint resume would pick first
    old_planner_zip(run / "model.zip", payload)
    resumed = subprocess.run([*args, "--timesteps", "6", "--resume"], cwd=REPO, env=env, capture_output=True,
                             text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert "no longer unpickles" in resumed.stderr and not marker.exists()
