"""The sweep: every run of an experiment whose CSV is not complete yet, in this process, in local
worker processes or on Ray, each run's CSV written the moment its result arrives.

:func:`run_sweep` skips the runs already done (:func:`eval.files.run_problem`), so an interrupted
sweep loses at most the runs in flight and a rerun redoes only what is missing; the workers write
nothing (results travel back to the driver). :class:`FolderLock` keeps one sweep per output
folder, :class:`SweepProgress` prices the runs left, :func:`combine` gathers the verified CSVs.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import pathlib
import sys
import time
from typing import Any, Callable, Sequence

from eval.configs import ConfigError
from eval.files import (DamagedRunFile, atomic_write_text, remove_stale_temp_files, run_problem, verify_run_csv,
                        write_run_csv)
from eval.runs import RunSpec, limit_threads, run_cost, run_one


class FolderLock:
    """One sweep (or report) per output folder, held for the sweep's life: an exclusive
    ``fcntl.flock`` on ``.qcp-bench.lock``. The kernel takes it atomically and releases it when its
    holder ends, however it ends (SIGKILL too), so a lock file that nobody holds is stale whatever
    it says (a killed sweep's, a malformed one) and is taken over; a held one is refused with a
    ConfigError. The file records its holder (pid and start time) only for that message, which names
    the pid when that very process (the pid with that start time, from /proc, running this same
    interpreter) still runs; otherwise it names no process."""

    NAME = ".qcp-bench.lock"

    def __init__(self, folder: pathlib.Path, what: str = "sweep") -> None:
        self.path, self.what = pathlib.Path(folder) / self.NAME, what
        self._fd: int | None = None

    def __enter__(self) -> "FolderLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            try:  # never through a symlink: the lock file is written, and must be the folder's own
                fd = os.open(self.path, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0), 0o666)
            except OSError as exc:
                raise ConfigError(f"--out {str(self.path.parent)!r}: its lock file {self.NAME} cannot be opened "
                                  f"({exc.strerror or exc}; a symlink or a folder there is not a lock file)") from None
            try:
                _flock(fd)
            except OSError:
                os.close(fd)
                raise ConfigError(self._in_use()) from None
            # the file locked must be the one at the path: a holder unlinks it as it ends, and a process
            # that opened it before that holds the lock of a file no one else opens (it tries again)
            try:
                here, held = os.stat(self.path), os.fstat(fd)
            except FileNotFoundError:
                os.close(fd)
                continue
            if (here.st_dev, here.st_ino) == (held.st_dev, held.st_ino):
                break
            os.close(fd)
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()} {process_start(os.getpid())}\n".encode())
        self._fd = fd
        return self

    def _in_use(self) -> str:
        owner = ""
        try:
            with open(self.path, "rb") as fh:
                pid, start = fh.read(100).decode("ascii").split()
            if pid.isdigit() and len(pid) <= 9 and int(pid) > 0 and process_start(int(pid)) == start != "None" \
                    and _same_program(int(pid)):
                owner = f" (pid {int(pid)})"
        except (OSError, ValueError):  # written by no sweep of this version, or being written: no name
            pass
        return (f"--out {str(self.path.parent)!r} is in use by another {self.what}{owner}; wait for it to end, "
                "or stop it, then run again")

    def __exit__(self, *exc: Any) -> None:
        if self._fd is not None:
            self.path.unlink(missing_ok=True)  # while still held, so that the next holder makes its own file
            os.close(self._fd)
            self._fd = None


def _flock(fd: int) -> None:
    """An exclusive lock on the open file ``fd``, or an OSError when another process holds one."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows: a lock on its first byte, released as flock is
        import msvcrt

        msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        return
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)


def process_start(pid: int) -> str | None:
    """When process ``pid`` started (clock ticks after boot, from /proc/PID/stat), which tells it
    from a later process given the same pid; None when it is gone or there is no /proc."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            fields = fh.read().rsplit(b")", 1)[1].split()
    except (OSError, IndexError, ValueError):
        return None
    return fields[19].decode() if len(fields) > 19 and fields[0] != b"Z" else None


def _same_program(pid: int) -> bool:
    """Whether process ``pid`` runs this very program (its /proc executable is this process's
    interpreter): a lock file that names init or a ``sleep`` never sends the user to stop it."""
    try:
        return os.readlink(f"/proc/{pid}/exe") == os.readlink("/proc/self/exe")
    except OSError:
        return False


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


# ---------------------------------------------------------------------- backends
def _watch_driver(driver: int) -> None:
    """Exit when the driver is gone (killed, even by SIGKILL): no orphan runs burn CPU. The driver
    is watched itself, not this process's parent: a worker forked by the forkserver keeps that
    server alive (it holds the server's pipe), so only the driver's end says the sweep is over."""
    while True:
        time.sleep(1.0)
        if not _alive(driver):
            os._exit(3)


def _init_worker(driver: int, game_modules: Sequence[str] = ()) -> None:
    limit_threads()
    import importlib

    if game_modules and os.getcwd() not in sys.path:  # where the driver found them (import_game_module)
        sys.path.insert(0, os.getcwd())
    for module in game_modules:  # the games the caller named as MODULE:ID (they register themselves)
        importlib.import_module(module)
    import threading

    threading.Thread(target=_watch_driver, args=(driver,), daemon=True).start()


#: what every run imports (torch, SB3, the games, the planners; torch._dynamo is what the first
#: torch optimizer imports, about 2 s): loaded once by the forkserver, so its forked workers start
#: warm instead of each importing for 5-6 s before its first run
WORKER_PRELOAD = ["eval.runs", "baselines", "torch._dynamo"]


def worker_context():
    """The start method of the local workers: a forkserver that preloads :data:`WORKER_PRELOAD`
    where the platform has one (as SB3's ``SubprocVecEnv``), else spawn."""
    if "forkserver" not in multiprocessing.get_all_start_methods():  # pragma: no cover - Windows
        return multiprocessing.get_context("spawn")
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(WORKER_PRELOAD)
    return ctx


def start_worker_server() -> None:
    """Start the forkserver now, so that its imports overlap the driver's own set-up and checks
    (the sweep's pool forks its workers from it later). Does nothing where there is none."""
    ctx = worker_context()
    if ctx.get_start_method() == "forkserver":
        from multiprocessing import forkserver

        forkserver.ensure_running()


class SweepProgress:
    """The sweep's progress bar (stderr) with an estimate of the time left that does not
    extrapolate from the first finished run: no estimate until a run has finished, then every run
    not finished yet costs its :func:`run_cost` at the seconds per unit measured on the finished
    runs (their ``run_time`` in the worker, without its start-up) of the same game and algorithm,
    else of the same algorithm, else of all, shared by the ``workers``."""

    def __init__(self, specs: Sequence[RunSpec], workers: int, disable: bool = False) -> None:
        self.pending = {s.name: s for s in specs}
        self.workers = max(1, workers)
        self.spent: dict[tuple, list[float]] = {}  # (game, algo) / (algo,) / () -> [seconds, cost]
        # a log file or a pipe gets a line every 5 % of the runs; a bar's carriage returns are for terminals
        self.total, self.finished = len(specs), 0
        self.lines = not disable and not sys.stderr.isatty()
        if self.lines:
            disable = True
        try:
            from tqdm import tqdm

            self.bar = tqdm(total=len(specs), desc="runs", unit="run", disable=disable, file=sys.stderr,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")
        except ImportError:  # pragma: no cover
            self.bar = None

    def seconds_left(self) -> float | None:
        """The estimate, or None before the first run has finished."""
        if not self.spent:
            return None
        total = 0.0
        for spec in self.pending.values():
            for key in ((spec.game, spec.algo), (spec.algo,), ()):
                if key in self.spent:
                    seconds, cost = self.spent[key]
                    total += run_cost(spec) * seconds / max(cost, 1e-12)
                    break
        return total / min(self.workers, max(len(self.pending), 1))

    def update(self, spec: RunSpec, run_time: float) -> None:
        self.pending.pop(spec.name, None)
        for key in ((spec.game, spec.algo), (spec.algo,), ()):
            spent = self.spent.setdefault(key, [0.0, 0.0])
            spent[0] += run_time
            spent[1] += run_cost(spec)
        self.finished += 1
        if self.lines and (20 * self.finished // self.total > 20 * (self.finished - 1) // self.total
                           or self.finished == self.total):
            left = self.seconds_left() if self.pending else 0.0
            print(f"runs: {self.finished}/{self.total} ({100 * self.finished / self.total:.0f}%), last {spec.name}"
                  + (f", about {time.strftime('%H:%M:%S', time.gmtime(left))} left" if self.pending and left else ""),
                  file=sys.stderr, flush=True)
        if self.bar is not None:
            left = self.seconds_left()
            self.bar.set_postfix_str(f"about {self.bar.format_interval(left)} left" if self.pending else "",
                                     refresh=False)
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _run_local(specs: list[RunSpec], workers: int, on_result: Callable[[RunSpec, dict], None]) -> None:
    if workers <= 1:
        for spec in specs:
            on_result(spec, run_one(spec))
        return
    from qcp_envs.registration import CALLER_GAME_MODULES

    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=worker_context(), initializer=_init_worker,
                                  initargs=(os.getpid(), list(CALLER_GAME_MODULES)))
    try:
        futures = {pool.submit(run_one, spec): spec for spec in specs}
        for fut in cf.as_completed(futures):
            try:
                result = fut.result()
            except Exception as exc:
                raise RuntimeError(f"run {futures[fut].name} failed: {type(exc).__name__}: {exc}") from exc
            on_result(futures[fut], result)
    except BaseException:  # interrupted or a run failed: stop the other runs now
        processes = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in processes:
            proc.terminate()
        raise
    pool.shutdown(wait=True)


def import_ray():
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("--backend ray needs Ray: pip install 'qcp-bench[ray]' (or pip install ray)") from exc
    return ray


def _run_ray(specs: list[RunSpec], address: str | None, workers: int, on_result, max_retries: int = 3) -> None:
    ray = import_ray()
    started_here = False
    if not ray.is_initialized():
        env_vars = {v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
        kwargs: dict[str, Any] = {"runtime_env": {"env_vars": env_vars}, "log_to_driver": False}
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False, **kwargs)
        started_here = True
    remote = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(run_one)
    try:
        pending = {remote.remote(spec): spec for spec in specs}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                spec = pending.pop(ref)
                on_result(spec, ray.get(ref))
    finally:
        if started_here:
            ray.shutdown()


def run_sweep(specs: list[RunSpec], out: pathlib.Path, *, backend: str = "local", workers: int = 2,
              address: str | None = None, progress: bool = True, log: Callable[[str], None] = print,
              max_retries: int = 3) -> dict[str, Any]:
    """Run every spec whose CSV is not complete yet; write each CSV as its run finishes.
    Returns ``{"done": [...names run now], "skipped": [...], "wall_time": s}``."""
    out = pathlib.Path(out)
    remove_stale_temp_files(out)  # of writes that were killed: a run's CSV is redone, the report rewritten
    problems = {s.name: run_problem(s, out) for s in specs}
    todo = [s for s in specs if problems[s.name] is not None]
    skipped = [s.name for s in specs if s not in todo]
    for s in todo:
        if problems[s.name] != "missing" and "another configuration" not in problems[s.name]:
            log(f"redoing {s.name}: {problems[s.name]}")
    if skipped:
        log(f"{len(skipped)} of {len(specs)} runs already complete in {out}; running the other {len(todo)}")
    done: list[str] = []
    times: dict[str, float] = {}

    if backend not in ("local", "ray"):
        raise ConfigError(f"unknown backend {backend!r}; use 'local' or 'ray'")
    bar = SweepProgress(todo, workers, disable=not progress)

    def on_result(spec: RunSpec, result: dict) -> None:
        write_run_csv(spec.csv_path(out), result["records"])
        done.append(spec.name)
        times[spec.name] = result["run_time"]
        bar.update(spec, result["run_time"])

    start = time.perf_counter()
    try:
        if todo and backend == "local":
            _run_local(todo, workers, on_result)
        elif todo:
            _run_ray(todo, address, workers, on_result, max_retries=max_retries)
    finally:
        bar.close()
    return {"done": done, "skipped": skipped, "wall_time": time.perf_counter() - start, "run_times": times}


def combine(specs: list[RunSpec], out: pathlib.Path) -> "Any":
    """All runs' CSVs as one DataFrame (written atomically to ``out/metrics.csv``)."""
    import pandas as pd

    frames = []
    for s in specs:
        if s.csv_path(out).is_file():
            try:
                frames.append(verify_run_csv(s.csv_path(out), s))
            except DamagedRunFile as exc:  # never counted: the next sweep redoes it
                print(f"warning: left out of the report: {exc}", file=sys.stderr)
    if not frames:
        raise RuntimeError(f"no run CSVs under {out / 'runs'}")
    frame = pd.concat(frames, ignore_index=True)
    atomic_write_text(out / "metrics.csv", frame.to_csv(index=False))
    return frame


__all__ = ["run_sweep", "FolderLock", "SweepProgress", "import_ray", "combine"]
