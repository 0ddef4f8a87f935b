"""Long runs under faults, with real processes and real SIGKILLs (to the whole process group, as
a lost machine or the OOM killer would): ``python -m eval paper`` and ``python -m train`` are
killed at random points, then run again until they finish; what they leave must equal what an
uninterrupted run leaves, timing columns aside. Sizes are the smallest that still have several
runs (eval) and several checkpoints (train) to lose."""

from __future__ import annotations

import json
import os
import pathlib
import random
import shutil
import signal
import stat
import subprocess
import sys
import time

import pandas as pd
import pytest

from eval.files import is_timing_column
from qcp_envs.metrics import REWARD_CURVES, TAGS

REPO = pathlib.Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
TRIALS = 5
UMASK = 0o027  # the reference runs are made under this umask: every file they write must be 0o640

#: 4 runs (1 game x 2 planners x 2 seeds) of the quick experiment, on 2 worker processes
SWEEP = ["-m", "eval", "paper", "--quick", "--games", "coopnav", "--algos", "qcp", "random-uct", "--seeds", "2",
         "--workers", "2", "--no-progress"]
#: 5 iterations of 3 steps, a checkpoint after each
TRAIN = ["-m", "train", "--algo", "qcp", "--env", "qcp/CoopNav-3-v0", "--seed", "1", "--timesteps", "15",
         "--checkpoint-freq", "3", "--set", "policy_steps=3", "--set", "n_simulations=3", "--set", "rollout.length=3",
         "--no-progress"]
RUN_NAME = "qcp_CoopNav-3-v0_s1"

#: runs ``python -m train`` with ``os.fsync`` wrapped: the process SIGKILLs itself in the N-th
#: checkpoint write (argv[1]), after the temp file is written and before it is renamed
KILL_IN_CHECKPOINT_WRITE = """
import os, runpy, signal, sys
target, seen, fsync = int(sys.argv.pop(1)), 0, os.fsync
def killing_fsync(fd):
    global seen
    if "_steps.zip" in os.readlink(f"/proc/self/fd/{fd}"):
        seen += 1
        if seen == target:
            os.kill(os.getpid(), signal.SIGKILL)
    fsync(fd)
os.fsync = killing_fsync
sys.argv[0] = "train"
runpy.run_module("train", run_name="__main__", alter_sys=True)
"""


def _start(args: list[str], umask: int | None = None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *args], cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=None if umask is None else (lambda: os.umask(umask)))


def _finish(args: list[str], umask: int | None = None) -> str:
    proc = _start(args, umask)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, f"{args} failed:\n{stdout[-3000:]}\n{stderr[-3000:]}"
    return stdout


def _when(ready, proc: subprocess.Popen, timeout: float = 120) -> float:
    """Wait until ``ready()`` (or ``proc`` ended); returns the time it became true."""
    deadline = time.monotonic() + timeout
    while not ready() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    return time.monotonic()


def _events(run_dir: pathlib.Path) -> int:
    """TensorBoard event files: learn() opens a new one when it starts."""
    return len(list(run_dir.rglob("events.out.tfevents.*")))


def _kill_group(proc: subprocess.Popen) -> bool:
    """SIGKILL the process and all its children; True if it was still running."""
    alive = proc.poll() is None
    if alive:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    return alive


def _kill_at_random(args: list[str], started, window: float, rng: random.Random) -> tuple[float, bool, float]:
    """Start ``args``, wait until ``started()`` (the work begins), SIGKILL the process group a
    random time into ``window`` seconds; returns (delay, whether it was still running, the
    seconds it ran for if it ended first)."""
    proc = _start(args)
    began = _when(started, proc)
    delay = rng.uniform(0, window)
    try:
        proc.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        return delay, _kill_group(proc), delay
    ran_for = time.monotonic() - began
    return delay, _kill_group(proc), ran_for


def _modes(folder: pathlib.Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): stat.S_IMODE(p.stat().st_mode) for p in folder.rglob("*") if p.is_file()}


def _table(path: pathlib.Path) -> pd.DataFrame:
    frame = pd.read_csv(path)
    frame = frame.drop(columns=[c for c in frame if is_timing_column(c)])
    return frame.sort_values(list(frame.columns[:4])).reset_index(drop=True)


# ---------------------------------------------------------------------------------------- eval
@pytest.fixture(scope="module")
def sweep_reference(tmp_path_factory) -> tuple[pathlib.Path, float]:
    """An uninterrupted sweep (under UMASK) and the seconds from the start of work (experiment.json
    written, the input checked) to the end of a second one: the first may compile numba's kernels
    (a fresh clone's cache is empty), the trials then run with them cached, and a window as long
    as a cold sweep would let most kills land after the end."""
    folder = tmp_path_factory.mktemp("sweep")
    for name in ("reference", "warm"):
        out = folder / name
        proc = _start([*SWEEP, "--out", str(out)], umask=UMASK)
        began = _when((out / "experiment.json").exists, proc)
        stdout, stderr = proc.communicate(timeout=300)
        assert proc.returncode == 0, stdout + stderr
    return folder / "reference", time.monotonic() - began


@pytest.mark.slow
def test_killed_sweeps_end_with_the_tables_of_an_uninterrupted_one(sweep_reference, tmp_path):
    reference, window = sweep_reference
    rng = random.Random(14)
    kills = []
    for trial in range(TRIALS):
        out = tmp_path / f"trial{trial}"
        args = [*SWEEP, "--out", str(out)]
        delay, killed, ran_for = _kill_at_random(args, (out / "experiment.json").exists, window, rng)
        if not killed:  # it ended first: the machine runs faster than when the window was measured
            window = ran_for  # (other processes slowed the reference): draw again over this sweep's time
            shutil.rmtree(out)
            delay, killed, ran_for = _kill_at_random(args, (out / "experiment.json").exists, window, rng)
        kills.append((round(delay, 2), killed))
        complete = 0
        for csv in (out / "runs").rglob("*.csv"):  # what a kill leaves is whole or absent
            frame = pd.read_csv(csv)
            assert len(frame) == int(frame["n_iterations"].iloc[0]), (trial, delay, csv)
            complete += 1
        stdout = _finish([*args, "--workers", "1"])  # the same tables whatever the workers (tested elsewhere)
        if killed and complete:
            assert f"{complete} of 4 runs already complete" in stdout, (trial, delay, stdout)
        assert not list(out.rglob("*.tmp")), (trial, delay)
        for name in ("metrics.csv", "results.csv", "runs_summary.csv"):
            pd.testing.assert_frame_equal(_table(out / name), _table(reference / name), obj=f"trial {trial}: {name}")
        assert json.loads((out / "claims.json").read_text()) == json.loads((reference / "claims.json").read_text())
    assert sum(killed for _, killed in kills) >= TRIALS - 1, kills  # a kill may land after the end, rarely
    print(f"eval: {TRIALS} trials, kills at (s after the work began, process alive): {kills}")


# ---------------------------------------------------------------------------------------- train
@pytest.fixture(scope="module")
def train_reference(tmp_path_factory) -> tuple[pathlib.Path, float]:
    """An uninterrupted training run (under UMASK) and the seconds from the start of its learning
    (its TensorBoard file is opened) to its end."""
    logdir = tmp_path_factory.mktemp("train")
    proc = _start([*TRAIN, "--logdir", str(logdir)], umask=UMASK)
    began = _when(lambda: _events(logdir) > 0, proc)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stdout + stderr
    return logdir / RUN_NAME, time.monotonic() - began


def _load(path: pathlib.Path):
    import gymnasium as gym

    import baselines
    import qcp_envs  # noqa: F401

    return baselines.load_agent("qcp", path, gym.make("qcp/CoopNav-3-v0"))


def _reproducible(history: list[dict]) -> list[dict]:
    return [{k: v for k, v in h.items() if not is_timing_column(k)} for h in history]


def _scalars(run_dir: pathlib.Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the run's TensorBoard folder as written (no purging of out-of-order steps)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    folders = {p.parent for p in run_dir.rglob("events.out.tfevents.*")}
    assert len(folders) == 1, sorted(folders)
    acc = EventAccumulator(str(folders.pop()), purge_orphaned_data=False)
    acc.Reload()
    measured = {TAGS[m] for m in TAGS if is_timing_column(m)} | {REWARD_CURVES[m] for m in REWARD_CURVES
                                                                if is_timing_column(m)}  # durations, CPU
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]
            if tag not in measured and "time" not in tag}


def _kill_in_checkpoint_write(args: list[str], k: int) -> bool:
    """Run ``args`` (python -m train ...) until it SIGKILLs itself inside its k-th checkpoint write;
    False if it finished first (fewer than k checkpoints were left to write)."""
    proc = subprocess.run([sys.executable, "-c", KILL_IN_CHECKPOINT_WRITE, str(k), *args[2:]], cwd=REPO, env=ENV,
                          capture_output=True, text=True, timeout=300, start_new_session=True)
    assert proc.returncode in (0, -signal.SIGKILL), proc.stdout + proc.stderr
    return proc.returncode == -signal.SIGKILL


#: the kills of each trial before the run is let finish: inside a checkpoint write, or at a random time
TRAIN_KILLS = [["write"], ["time"], ["write", "time"], ["time", "write"], ["write"]]


@pytest.mark.slow
def test_killed_training_resumes_to_the_model_of_an_uninterrupted_run(train_reference, tmp_path):
    reference, window = train_reference
    expected = _reproducible(_load(reference / "model.zip").history)
    expected_scalars = _scalars(reference)
    rng = random.Random(41)
    kills = []
    for trial, plan in enumerate(TRAIN_KILLS):
        logdir = tmp_path / f"trial{trial}"
        run_dir = logdir / RUN_NAME
        args = [*TRAIN, "--logdir", str(logdir), "--resume"]
        for kind in plan:
            if kind == "write":  # its temp file is written, not yet renamed: the old checkpoints must do
                k = rng.randint(1, 4) if not run_dir.exists() else 1
                killed = _kill_in_checkpoint_write(args, k)
                assert not killed or list((run_dir / "checkpoints").glob(".*.tmp")), "not killed inside the write"
                kills.append((f"in checkpoint write {k}", killed))
            else:
                before = _events(run_dir)
                delay, killed, _ = _kill_at_random(args, lambda: _events(run_dir) > before, window, rng)
                kills.append((f"{delay:.2f} s into learning", killed))
            for path in (run_dir / "checkpoints").glob("*_steps.zip"):  # each holds the steps its name says
                n = int(path.name.split("_")[1])
                saved = _load(path)
                assert (saved.num_timesteps, saved._completed_timesteps, len(saved.history)) == (n, n, n // 3)
        _finish(args)
        resumed = _load(run_dir / "model.zip")
        assert _reproducible(resumed.history) == expected, (trial, kills)
        assert _scalars(run_dir) == expected_scalars, (trial, kills)  # one curve per tag, each step once
        assert not list(run_dir.rglob("*.tmp"))
    assert sum(killed for _, killed in kills) >= len(kills) - 1, kills  # a timed kill may land after the end
    print(f"train: {TRIALS} trials, kills (what, process alive): {kills}")


@pytest.mark.slow
def test_files_follow_the_umask(sweep_reference, train_reference):
    for folder in (sweep_reference[0], train_reference[0]):
        modes = _modes(folder)
        assert modes and all(mode == 0o666 & ~UMASK for mode in modes.values()), {
            f: oct(m) for f, m in modes.items() if m != 0o666 & ~UMASK}
