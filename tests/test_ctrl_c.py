"""Ctrl-C during ``python -m train`` tells the truth (issue 38 item 6), done for real: a subprocess
gets real SIGINTs, one or a burst a few milliseconds apart, at a moment while it trains. It saves
the last completed iteration (never less than the progress lines showed completed), says what it
saved in one line, and exits 130, never "nothing was saved" once an iteration had completed and
never killed by the signal (-2)."""

from __future__ import annotations

import os
import pathlib
import re
import signal
import subprocess
import sys
import time

import pytest

REPO = pathlib.Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
TRAIN = ["-m", "train", "--algo", "qcp", "--env", "qcp/CoopNav-3-v0", "--seed", "2", "--set", "policy_steps=2",
         "--set", "n_simulations=3", "--set", "rollout.length=2", "--timesteps", "400", "--checkpoint-freq", "1000"]
RUN = "qcp_CoopNav-3-v0_s2"


def _start(args: list[str]) -> subprocess.Popen:
    # a terminal's Ctrl-C even where this test inherited SIGINT ignored (a background job of a
    # non-interactive shell): a caught signal is reset to its default at exec, an ignored one stays so
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return subprocess.Popen([sys.executable, *args], cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    finally:
        signal.signal(signal.SIGINT, previous)


def _interrupt(proc: subprocess.Popen, signals: int, gap: float) -> str:
    for i in range(signals):
        if i:
            time.sleep(gap)
        proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=180)
    return err


def _progress_steps(line: str) -> int:
    m = re.search(r"(\d+)/\d+ timesteps", line) or re.search(r"(\d+) timesteps", line)
    assert m, line
    return int(m.group(1))


SLOW = pytest.mark.slow  # a training subprocess each (about 10 s): the double Ctrl-C in the default tier


@pytest.mark.parametrize("signals, gap, delay", [
    pytest.param(1, 0.0, 0.0, id="one", marks=SLOW),
    pytest.param(2, 0.003, 0.0, id="two 3 ms apart"),
    pytest.param(2, 0.003, 0.05, id="two 3 ms apart later", marks=SLOW),
    pytest.param(5, 0.001, 0.02, id="five 1 ms apart", marks=SLOW),
    pytest.param(3, 0.01, 0.11, id="three 10 ms apart", marks=SLOW)])
def test_ctrl_c_saves_the_last_completed_iteration_and_says_so(tmp_path, signals, gap, delay):
    logdir = tmp_path / "runs"
    proc = _start([*TRAIN, "--logdir", str(logdir)])
    lines = []
    while len(lines) < 3:  # a progress line per 20 timesteps: let 30 iterations complete
        line = proc.stdout.readline()
        assert line, f"train ended early: {proc.stderr.read()}"
        if " timesteps (" in line:  # not the line saying which search runs
            lines.append(line)
    shown = _progress_steps(lines[-1])
    time.sleep(delay)  # somewhere in an iteration, its commit, or a snapshot of it
    err = _interrupt(proc, signals, gap)
    assert proc.returncode == 130, (proc.returncode, err)
    said = [e for e in err.splitlines() if e.strip()]
    assert "Traceback" not in err and len(said) == 1, err
    assert "nothing" not in err and "interrupted: saved" in err, err
    checkpoints = sorted((logdir / RUN / "checkpoints").glob("*_steps.zip"))
    assert len(checkpoints) == 1, checkpoints
    steps = int(checkpoints[0].stem.split("_")[-2])
    assert steps >= shown and f"({steps} timesteps" in said[0] and str(checkpoints[0]) in said[0]
    from baselines import load_agent

    agent = load_agent("qcp", checkpoints[0])
    assert agent.num_timesteps == steps and len(agent.history) == agent.iteration == steps // 2


@pytest.mark.slow
def test_ctrl_c_before_an_iteration_completed_says_nothing_was_saved(tmp_path):
    """While it starts (before training): one line, 130, and nothing in the run folder's checkpoints."""
    logdir = tmp_path / "runs"
    proc = _start([*TRAIN, "--logdir", str(logdir)])
    time.sleep(0.5)  # importing: before any iteration
    err = _interrupt(proc, 2, 0.003)
    assert proc.returncode == 130, (proc.returncode, err)
    assert "Traceback" not in err and len([e for e in err.splitlines() if e.strip()]) == 1, err
    assert "nothing was saved" in err
    assert not list((logdir / RUN / "checkpoints").glob("*_steps.zip"))


@pytest.mark.slow
def test_ctrl_c_twice_saves_an_sb3_learner_as_it_is(tmp_path):
    """An SB3 learner commits every step: two Ctrl-C's 3 ms apart save it with at least the
    timesteps its progress lines showed, in one line, exit 130."""
    logdir = tmp_path / "runs"
    proc = _start(["-m", "train", "--algo", "dqn", "--env", "qcp/CoopNav-3-v0", "--seed", "2", "--set",
                   "learning_starts=50", "--set", "buffer_size=1000", "--set", "batch_size=32", "--set", "log_every=100",
                   "--timesteps", "40000", "--checkpoint-freq", "1000000", "--logdir", str(logdir)])
    lines = []
    while len(lines) < 2:
        line = proc.stdout.readline()
        assert line, f"train ended early: {proc.stderr.read()}"
        if " timesteps (" in line:  # not the line saying which search runs
            lines.append(line)
    shown = _progress_steps(lines[-1])
    err = _interrupt(proc, 2, 0.003)
    assert proc.returncode == 130, (proc.returncode, err)
    said = [e for e in err.splitlines() if e.strip()]
    assert "Traceback" not in err and len(said) == 1 and "interrupted: saved" in said[0], err
    (checkpoint,) = (logdir / "dqn_CoopNav-3-v0_s2" / "checkpoints").glob("*_steps.zip")
    steps = int(checkpoint.stem.split("_")[-2])
    assert steps >= shown and f"({steps} timesteps)" in said[0]
    from baselines import load_agent

    assert load_agent("dqn", checkpoint).num_timesteps == steps


@pytest.mark.slow
@pytest.mark.parametrize("signals, gap", [(2, 0.003), (5, 0.001)], ids=["two 3 ms apart", "five 1 ms apart"])
def test_ctrl_c_in_eval_paper_keeps_the_finished_runs_in_one_line(tmp_path, signals, gap):
    out = tmp_path / "out"
    proc = _start(["-m", "eval", "paper", "--quick", "--games", "coopnav", "--algos", "random-uct", "vanilla-uct",
                   "--out", str(out), "--workers", "1", "--no-progress"])
    deadline = time.time() + 300
    while not list(out.glob("runs/*/*/*.csv")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)  # a run finished: the sweep is in its work
    assert proc.poll() is None, proc.stderr.read()
    err = _interrupt(proc, signals, gap)
    assert proc.returncode == 130, (proc.returncode, err)
    said = [e for e in err.splitlines() if e.strip()]
    assert "Traceback" not in err and len(said) == 1 and "the finished runs are kept" in said[0], err
    assert not (out / ".qcp-bench.lock").exists()


def test_main_called_in_process_gives_the_callers_sigint_handler_back(capsys):
    """The CLIs' first-Ctrl-C-only handler is theirs for their call: an in-process caller (a test, a
    notebook) gets Python's own handler back when main returns or exits."""
    from eval.__main__ import main as eval_main
    from train.__main__ import main as train_main

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        assert eval_main(["list"]) == 0
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        with pytest.raises(SystemExit):
            train_main(["--algo", "nope", "--env", "qcp/CoopNav-3-v0"])
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, previous)
