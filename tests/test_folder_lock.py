"""One sweep per output folder (eval.sweep.FolderLock, issue 38 item 5): many processes started
at once never hold one folder together, whether its lock file is new, left by a killed sweep or
malformed; a lock file that no live sweep holds is taken over whatever pid it names; the message
names the holder only when that very process holds it."""

from __future__ import annotations

import multiprocessing
import os
import pathlib
import signal
import subprocess
import time

import pytest

from eval.configs import ConfigError
from eval.sweep import FolderLock

N_PROCESSES = 80
HOLD_SECONDS = 0.3


def _contender(folder: str, log: str, go: int, release: int) -> None:
    """Wait for the pipe ``go`` to close (every waiter wakes at once), take the lock; while
    holding it, mark ``inside`` (a second holder finds the mark and records an overlap)."""
    log_dir, pid = pathlib.Path(log), os.getpid()
    os.close(release)  # the parent's copy alone keeps the barrier shut
    os.read(go, 1)
    try:
        with FolderLock(pathlib.Path(folder)):
            inside = log_dir / "inside"
            try:
                os.close(os.open(inside, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
            except FileExistsError:
                (log_dir / f"overlap-{pid}").touch()
            time.sleep(HOLD_SECONDS)
            inside.unlink(missing_ok=True)
            (log_dir / f"held-{pid}").touch()
    except ConfigError as exc:
        (log_dir / f"refused-{pid}").write_text(str(exc))
    except BaseException as exc:  # anything else is a failure of the lock, recorded for the test
        (log_dir / f"crashed-{pid}").write_text(repr(exc))
    finally:
        os._exit(0)


def _killed_holder(folder: pathlib.Path) -> None:
    """A lock file left by a sweep killed while it held the folder (SIGKILL: no clean-up ran)."""
    ctx = multiprocessing.get_context("fork")
    ready = ctx.Event()

    def hold():
        lock = FolderLock(folder)
        lock.__enter__()
        ready.set()
        time.sleep(60)

    child = ctx.Process(target=hold)
    child.start()
    assert ready.wait(30)
    os.kill(child.pid, signal.SIGKILL)
    child.join()
    assert (folder / FolderLock.NAME).exists()


@pytest.mark.parametrize("start", ["fresh", "killed holder", "malformed", "unrelated live pid"])
def test_synchronised_starts_never_hold_one_folder_twice(tmp_path, start):
    folder, log = tmp_path / "out", tmp_path / "log"
    folder.mkdir()
    log.mkdir()
    lock = folder / FolderLock.NAME
    if start == "killed holder":
        _killed_holder(folder)
    elif start == "malformed":
        lock.write_bytes(b"\xff\x00 not a pid\n")
    elif start == "unrelated live pid":
        lock.write_text("1\n")
    ctx = multiprocessing.get_context("fork")
    go, release = os.pipe()  # the barrier: closing its write end wakes every reader at once
    children = [ctx.Process(target=_contender, args=(str(folder), str(log), go, release)) for _ in range(N_PROCESSES)]
    for child in children:
        child.start()
    os.close(go)
    time.sleep(1.0)  # all of them waiting at the barrier
    os.close(release)
    for child in children:
        child.join(60)
    stuck = [child for child in children if child.is_alive()]
    for child in stuck:
        child.kill()
    assert not stuck, f"{len(stuck)} contenders never ended"
    names = [p.name for p in log.iterdir()]
    assert not [n for n in names if n.startswith("crashed")], [(log / n).read_text() for n in names if "crashed" in n]
    assert not [n for n in names if n.startswith("overlap")], "two processes held the folder at once"
    held = [n for n in names if n.startswith("held")]
    refused = [n for n in names if n.startswith("refused")]
    assert len(held) >= 1 and len(held) + len(refused) == N_PROCESSES
    assert all("in use by another sweep" in (log / n).read_text() for n in refused)
    assert not lock.exists()  # the last holder removed it


@pytest.mark.parametrize("content", ["1\n", "1 1\n", "-1\n", "0\n", "99999999999999999999\n",
                                     "99999999999999999999 5\n", "", "garbage\n", "\xff\n"],
                         ids=["pid 1", "pid 1 wrong start", "-1", "0", "20 digits", "20 digits and start", "empty",
                              "garbage", "bad bytes"])
def test_a_lock_file_no_process_holds_is_taken_over(tmp_path, content):
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / FolderLock.NAME).write_bytes(content.encode("utf-8", "surrogateescape") if content != "\xff\n"
                                           else b"\xff\n")
    with FolderLock(folder):
        pid, start = (folder / FolderLock.NAME).read_text().split()
        assert int(pid) == os.getpid()
    assert not (folder / FolderLock.NAME).exists()


def test_a_lock_naming_a_live_unrelated_process_is_taken_over(tmp_path):
    sleeper = subprocess.Popen(["sleep", "30"])
    try:
        folder = tmp_path / "out"
        folder.mkdir()
        (folder / FolderLock.NAME).write_text(f"{sleeper.pid}\n")
        with FolderLock(folder):
            pass
    finally:
        sleeper.kill()
        sleeper.wait()


def _hold_with(path: pathlib.Path, content: str) -> int:
    """Hold ``path``'s lock as another holder would (an flock of another open file), ``content`` in it."""
    import fcntl

    fd = os.open(path, os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    os.ftruncate(fd, 0)
    os.write(fd, content.encode())
    return fd


def test_the_message_names_the_holder_only_when_that_very_process_holds_it(tmp_path):
    from eval.sweep import process_start

    folder = tmp_path / "out"
    folder.mkdir()
    path = folder / FolderLock.NAME
    me = os.getpid()
    cases = {f"{me} {process_start(me)}\n": f"(pid {me})",  # the holder itself, as a sweep writes it
             f"1 {process_start(1)}\n": None,  # a live process (init) that is no sweep: never named
             f"{me} 12345\n": None,  # a pid whose start time is another process's
             "99999999999999999999 1\n": None, "-1 5\n": None, "": None, "\xff\xfe": None}
    for content, named in cases.items():
        fd = _hold_with(path, content)
        try:
            with pytest.raises(ConfigError) as info:
                with FolderLock(folder):
                    pass
        finally:
            os.close(fd)
        message = str(info.value)
        assert "is in use by another sweep" in message and "\n" not in message
        if named:
            assert named in message, (content, message)
        else:
            assert "pid" not in message, (content, message)
        path.unlink()


def test_a_sweep_holding_the_folder_is_named_and_a_killed_one_is_not(tmp_path):
    ctx = multiprocessing.get_context("fork")
    ready, done = ctx.Event(), ctx.Event()
    folder = tmp_path / "out"

    def hold():
        with FolderLock(folder):
            ready.set()
            done.wait(60)

    child = ctx.Process(target=hold)
    child.start()
    try:
        assert ready.wait(30)
        with pytest.raises(ConfigError, match=rf"in use by another sweep \(pid {child.pid}\)"):
            with FolderLock(folder):
                pass
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.join()
    with FolderLock(folder):  # its kernel lock went with it
        pass


def test_a_lock_path_that_is_a_symlink_or_a_folder_is_refused_and_nothing_is_written_through_it(tmp_path):
    folder, target = tmp_path / "out", tmp_path / "precious.txt"
    folder.mkdir()
    target.write_text("keep me\n")
    (folder / FolderLock.NAME).symlink_to(target)
    with pytest.raises(ConfigError, match="cannot be opened"):
        with FolderLock(folder):
            pass
    assert target.read_text() == "keep me\n"
    (folder / FolderLock.NAME).unlink()
    (folder / FolderLock.NAME).mkdir()
    with pytest.raises(ConfigError, match="cannot be opened"):
        with FolderLock(folder):
            pass
