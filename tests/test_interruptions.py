"""What users do to long runs, done for real in subprocesses: Ctrl-C during ``train``, a rerun into
a used folder, a full disk (a real tmpfs of a few kilobytes), two sweeps on one folder, names that
try to leave the output folder, and ``eval report`` on a folder of another experiment."""

from __future__ import annotations

import errno
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import pandas as pd
import pytest

REPO = pathlib.Path(__file__).resolve().parent.parent
ENV = {**os.environ, "PYTHONWARNINGS": "ignore", "OMP_NUM_THREADS": "1"}
TRAIN = ["-m", "train", "--algo", "qcp", "--env", "qcp/CoopNav-3-v0", "--seed", "2", "--set", "policy_steps=2",
         "--set", "n_simulations=3", "--set", "rollout.length=2"]


def run(args, timeout=300, **kw):
    return subprocess.run([sys.executable, *args], cwd=REPO, env=ENV, capture_output=True, text=True,
                          timeout=timeout, **kw)


def error_lines(proc) -> list[str]:
    return [line for line in proc.stderr.splitlines() if line.strip()]


@pytest.mark.slow
def test_ctrl_c_saves_the_last_iteration_and_says_how_to_resume(tmp_path):
    logdir = tmp_path / "runs"
    args = [*TRAIN, "--timesteps", "40", "--checkpoint-freq", "1000", "--logdir", str(logdir)]
    # a terminal's Ctrl-C, even where this test inherited SIGINT ignored (as a job started in the
    # background by a non-interactive shell does): a caught signal is reset to its default at exec,
    # an ignored one stays ignored, so the child is started while this process catches SIGINT
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        proc = subprocess.Popen([sys.executable, *args], cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
    finally:
        signal.signal(signal.SIGINT, previous)
    lines = []
    while len(lines) < 3:  # a progress line per 2 timesteps: let 3 iterations complete
        line = proc.stdout.readline()
        assert line, f"train ended early: {proc.stderr.read()}"
        if " timesteps (" in line:  # not the line saying which search runs
            lines.append(line)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and len([e for e in err.splitlines() if e.strip()]) == 1, err
    assert "--resume" in err and "interrupted: saved" in err
    checkpoints = sorted((logdir / "qcp_CoopNav-3-v0_s2" / "checkpoints").glob("*_steps.zip"))
    assert len(checkpoints) == 1 and int(checkpoints[0].stem.split("_")[-2]) >= 6
    # the command it printed finishes the run as an uninterrupted one would have
    command = err.split("continue with: ", 1)[1].split()
    assert command[:3] == ["python", "-m", "train"]
    resumed = run(command[1:])
    assert resumed.returncode == 0, resumed.stderr
    fresh = run([*TRAIN, "--timesteps", "40", "--checkpoint-freq", "1000", "--logdir", str(tmp_path / "fresh")])
    assert fresh.returncode == 0
    from baselines import load_agent

    a = load_agent("qcp", logdir / "qcp_CoopNav-3-v0_s2" / "model.zip")
    b = load_agent("qcp", tmp_path / "fresh" / "qcp_CoopNav-3-v0_s2" / "model.zip")
    untimed = [{k: v for k, v in h.items() if not (k.endswith("_time") or k == "cpu_seconds")} for h in a.history]
    assert untimed == [{k: v for k, v in h.items() if not (k.endswith("_time") or k == "cpu_seconds")}
                       for h in b.history]


@pytest.mark.slow
def test_a_used_run_folder_needs_resume_or_overwrite_and_old_checkpoints_are_pruned(tmp_path):
    logdir = tmp_path / "runs"
    first = run([*TRAIN, "--timesteps", "12", "--checkpoint-freq", "2", "--keep-checkpoints", "2",
                 "--logdir", str(logdir)])
    assert first.returncode == 0, first.stderr
    folder = logdir / "qcp_CoopNav-3-v0_s2"
    assert sorted(p.name for p in (folder / "checkpoints").glob("*.zip")) == ["qcp_10_steps.zip", "qcp_12_steps.zip"]
    again = run([*TRAIN, "--timesteps", "4", "--logdir", str(logdir)])
    assert again.returncode == 2 and "already holds a run" in again.stderr and "--overwrite" in again.stderr
    assert (folder / "checkpoints" / "qcp_12_steps.zip").exists()  # nothing was touched
    over = run([*TRAIN, "--timesteps", "4", "--checkpoint-freq", "2", "--logdir", str(logdir), "--overwrite"])
    assert over.returncode == 0, over.stderr
    assert sorted(p.name for p in (folder / "checkpoints").glob("*.zip")) == ["qcp_2_steps.zip", "qcp_4_steps.zip"]
    assert [p.name for p in folder.glob("qcp_[0-9]*")] == ["qcp_1"]  # one TensorBoard run: the new one


@pytest.mark.parametrize("argv, words", [
    (["--name", "../../escaped"], ["--name must be a plain name", "'../../escaped'"]),
    (["--name", ".hidden"], ["--name must be a plain name"]),
    (["--env", "CartPole-v1"], ["'CartPole-v1' is not a qcp game"]),
    (["--keep-checkpoints", "0"], ["--keep-checkpoints must be >= 1"]),
])
@pytest.mark.slow
def test_train_names_and_games_are_checked(tmp_path, argv, words):
    args = [*TRAIN, "--timesteps", "2", "--logdir", str(tmp_path / "runs")]
    if "--env" in argv:
        args[args.index("--env") + 1] = argv[1]
    else:
        args += argv
    proc = run(args)
    assert proc.returncode == 2 and all(w in proc.stderr for w in words), proc.stderr
    errors = [line for line in error_lines(proc) if "error:" in line]
    assert len(errors) == 1 and "Traceback" not in proc.stderr and "usage:" not in proc.stderr  # one line
    assert not (tmp_path / "escaped").exists() and not any(tmp_path.glob("*/escaped"))


@pytest.mark.slow
def test_a_game_key_cannot_leave_the_output_folder(tmp_path):
    config = tmp_path / "exp.yaml"
    config.write_text("experiment: x\nseeds: 1\nalgorithms: [random-uct]\n"
                      "games: {'../../victim': {env: qcp/CoopNav-3-v0, iterations: 1, planner: {policy_steps: 1, "
                      "n_simulations: 2}}}\n")
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "keep.txt").write_text("mine")
    proc = run(["-m", "eval", "paper", "--config", str(config), "--out", str(tmp_path / "a" / "b" / "out"),
                "--workers", "1", "--no-progress"])
    assert proc.returncode == 2 and "must be a plain name" in proc.stderr and "'../../victim'" in proc.stderr
    assert (victim / "keep.txt").read_text() == "mine" and sorted(p.name for p in victim.iterdir()) == ["keep.txt"]


@pytest.fixture(scope="module")
def small_sweep(tmp_path_factory) -> pathlib.Path:
    out = tmp_path_factory.mktemp("sweep") / "out"
    proc = run(["-m", "eval", "paper", "--quick", "--games", "coopnav", "--algos", "random-uct", "vanilla-uct",
                "--out", str(out), "--workers", "1", "--no-progress"], timeout=600)
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.mark.slow
def test_a_second_sweep_on_the_same_folder_is_refused(small_sweep, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(small_sweep, out)
    (out / "runs" / "coopnav" / "random-uct" / "seed100.csv").unlink()  # work for the first sweep
    args = ["-m", "eval", "paper", "--quick", "--games", "coopnav", "--algos", "random-uct", "vanilla-uct",
            "--out", str(out), "--workers", "1", "--no-progress"]
    first = subprocess.Popen([sys.executable, *args], cwd=REPO, env=ENV, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    lock = out / ".qcp-bench.lock"
    deadline = time.time() + 120
    while not lock.exists() and time.time() < deadline:
        time.sleep(0.05)
    assert lock.exists(), "the first sweep took no lock"
    second = run(args)
    assert second.returncode == 2 and f"pid {first.pid}" in second.stderr and "in use by another sweep" in second.stderr
    assert first.wait(timeout=300) == 0, first.stderr.read()
    assert not lock.exists()
    # a lock left by a killed sweep does not block the next one
    lock.write_text("999999\n")
    assert run(args).returncode == 0 and not lock.exists()


@pytest.mark.slow
def test_eval_report_reports_the_run_in_the_folder(small_sweep, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(small_sweep, out)
    before = {name: (out / name).read_text() for name in ("results.csv", "claims.json", "per_seed.csv")}
    proc = run(["-m", "eval", "report", "--out", str(out)])  # without --quick: experiment.json says it
    assert proc.returncode == 0, proc.stderr
    assert "report: reading the CSVs of 4 runs" in proc.stdout
    for name, text in before.items():
        assert (out / name).read_text() == text, name
    assert (out / "results.md").read_text().splitlines()[2].startswith("**Quick smoke run**")
    # flags that would describe another experiment are named and ignored
    noted = run(["-m", "eval", "report", "--out", str(out), "--seeds", "5"])
    assert noted.returncode == 0 and "ignoring --seeds" in noted.stderr
    for folder, words in ((tmp_path / "empty", "holds no experiment.json"), (tmp_path / "missing", "holds no")):
        if folder.name == "empty":
            folder.mkdir()
        bad = run(["-m", "eval", "report", "--out", str(folder)])
        assert bad.returncode == 2 and words in bad.stderr and "Traceback" not in bad.stderr


@pytest.fixture()
def tiny_disk(tmp_path):
    mount = tmp_path / "disk"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.decode().strip()}")
    yield mount
    subprocess.run(["umount", str(mount)], capture_output=True)


def _fill_leaving(path: pathlib.Path, room: int) -> None:
    """Fill the file system of ``path`` to the last block, then give back ``room`` bytes (file sizes
    do not add up to the blocks a file system uses, so the filler is measured by the file system)."""
    with open(path, "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * 4096)
        except OSError as exc:
            assert exc.errno == errno.ENOSPC, exc
    os.truncate(path, max(path.stat().st_size - room, 0))


@pytest.mark.slow
def test_a_full_disk_is_one_line_and_leaves_nothing_half_written(small_sweep, tiny_disk):
    trained = run([*TRAIN, "--timesteps", "200", "--logdir", str(tiny_disk / "runs")])
    assert trained.returncode == 2, trained.stderr
    assert "no space left on the device" in trained.stderr and "Traceback" not in trained.stderr
    assert not list(tiny_disk.rglob("*.tmp"))
    for path in tiny_disk.rglob("*.zip"):  # whatever was written is whole
        from baselines import load_agent

        load_agent("qcp", path)
    shutil.rmtree(tiny_disk / "runs")
    out = tiny_disk / "out"
    out.mkdir()
    for name in ("experiment.json",):
        shutil.copy(small_sweep / name, out / name)
    shutil.copytree(small_sweep / "runs", out / "runs")
    _fill_leaving(tiny_disk / "filler", 24 * 1024)
    report = run(["-m", "eval", "report", "--out", str(out)])
    assert report.returncode == 2 and "no space left on the device" in report.stderr, report.stderr
    assert not list(out.rglob("*.tmp"))
    have = {p.name for p in out.iterdir()}
    assert ("results.md" in have) == ("claims.md" in have)  # both reports of the run, or neither
    for name in ("results.csv", "per_seed.csv"):
        if (out / name).exists():
            pd.read_csv(out / name)  # whole
    if (out / "claims.json").exists():
        json.loads((out / "claims.json").read_text())


@pytest.mark.slow
def test_a_resume_after_a_kill_before_learning_logs_to_algo_1(tmp_path):
    folder = tmp_path / "runs" / "qcp_CoopNav-3-v0_s2"
    folder.mkdir(parents=True)
    (folder / "config.yaml").write_text("algo: qcp\n")  # what a kill right after start-up leaves
    proc = run([*TRAIN, "--timesteps", "2", "--logdir", str(tmp_path / "runs"), "--resume"])
    assert proc.returncode == 0, proc.stderr
    assert [p.name for p in folder.glob("qcp_[0-9]*")] == ["qcp_1"]
    assert list((folder / "qcp_1").glob("events.out.tfevents.*"))


def _stat(pid: int | str) -> list[str] | None:
    """The fields of /proc/PID/stat after the command name (state, parent, ...); None when gone."""
    try:
        return pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None


def _descendants(pid: int) -> set[int]:
    """Every live process below ``pid`` (from /proc: parent links)."""
    parents = {}
    for entry in pathlib.Path("/proc").iterdir():
        if entry.name.isdigit() and (fields := _stat(entry.name)) is not None:
            parents[int(entry.name)] = int(fields[1])
    found, todo = set(), [pid]
    while todo:
        parent = todo.pop()
        children = [p for p, pp in parents.items() if pp == parent]
        found.update(children)
        todo.extend(children)
    return found


def _alive(pid: int) -> bool:
    fields = _stat(pid)
    return fields is not None and fields[0] != "Z"  # a zombie has ended and waits to be reaped


@pytest.mark.slow
@pytest.mark.skipif(not pathlib.Path("/proc/self/stat").exists(), reason="reads processes from /proc")
def test_a_killed_sweep_leaves_no_worker_running(tmp_path):
    """SIGKILL to the driver alone (not its group): its workers, forked from the forkserver, see
    the server end with the driver and stop within seconds instead of finishing their runs."""
    out = tmp_path / "out"
    driver = subprocess.Popen([sys.executable, "-m", "eval", "paper", "--quick", "--games", "handover", "--out",
                               str(out), "--workers", "2", "--no-progress"], cwd=REPO, env=ENV,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 240
        while not any((out / "runs").glob("*/*/*.csv")) and time.time() < deadline and driver.poll() is None:
            time.sleep(0.1)  # a run has finished: both workers are up and busy
        started = _descendants(driver.pid)
        assert driver.poll() is None and len(started) >= 3, "the sweep ended before it could be killed"
        driver.kill()
        driver.wait()
        deadline = time.time() + 30
        while any(_alive(p) for p in started) and time.time() < deadline:
            time.sleep(0.2)
        assert not [p for p in started if _alive(p)], "processes of the killed sweep kept running"
    finally:
        if driver.poll() is None:
            driver.kill()
