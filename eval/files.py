"""The files eval and train write, and the run CSVs the sweep reads back.

Every file is written atomically (:func:`atomic_write_bytes`: a temp file in the same folder,
fsync, ``os.replace``), so a kill at any moment leaves the old file or the new one; the temp files
of killed writes are removed by :func:`remove_stale_temp_files`. An output folder is checked
before the first write (:func:`check_output_dir`). A run's CSV is written with a checksum record
beside it (:func:`write_run_csv`) and counts as done only when it verifies against its spec
(:func:`verify_run_csv`, :func:`run_problem`).

train imports this module too: train already depends on :mod:`eval.configs` (the config files and
``ConfigError``), and nothing here imports train, so there is no cycle.
"""

from __future__ import annotations

import hashlib
import io
import os
import pathlib
import re
import secrets
from typing import TYPE_CHECKING, Any

from eval.configs import ConfigError
from qcp_envs.metrics import SHARED_KEYS

if TYPE_CHECKING:  # for the annotations only
    from eval.runs import RunSpec


# ---------------------------------------------------------------------- writing files
def atomic_write_bytes(path: pathlib.Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder, fsync and ``os.replace``: a
    reader sees the old file or the new one, never a half-written one. The file's mode follows the
    umask, as a plain ``open(path, "w")`` would."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    # mode 0o666 less the umask, as open() gives (tempfile.mkstemp would make every file 0600)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def remove_stale_temp_files(folder: pathlib.Path) -> None:
    """Delete the temp files that :func:`atomic_write_bytes` left under ``folder`` when it was killed
    before its rename (the files they were for are written again)."""
    for stale in pathlib.Path(folder).rglob(".*.tmp"):
        stale.unlink(missing_ok=True)


def atomic_write_text(path: pathlib.Path, text: str) -> None:
    """:func:`atomic_write_bytes` for text (UTF-8, newlines as given)."""
    atomic_write_bytes(path, text.encode("utf-8"))


def check_output_dir(path: pathlib.Path, option: str) -> pathlib.Path:
    """Create the folder ``path`` (with its parents) and write a probe file in it; a ConfigError
    naming ``option``, the path and the reason when it cannot be used (a file in the way, no
    permission, a read-only file system)."""
    path = pathlib.Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocker = next((p for p in (path, *path.parents) if p.exists() and not p.is_dir()), path)
        raise ConfigError(f"{option} {str(path)!r} cannot be created: {str(blocker)!r} is a file") from None
    except OSError as exc:
        raise ConfigError(f"{option} {str(path)!r} cannot be created: {exc.strerror or exc}") from None
    probe = path / f".qcp-bench-probe-{os.getpid()}"
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666))
        os.unlink(probe)
    except OSError as exc:
        raise ConfigError(f"{option} {str(path)!r} is not writable: {exc.strerror or exc}") from None
    return path


def read_json(path: pathlib.Path) -> Any:
    """A JSON file eval reads (experiment.json, claims.json, timing.json) within the bounds of
    :func:`qcp_agents.serialization.parse_json` (its size, read no further, and its depth); a
    ConfigError that names the file and the bound otherwise."""
    from qcp_agents.serialization import MAX_JSON_BYTES, ModelFileError, parse_json

    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_JSON_BYTES + 1)
        return parse_json(raw, str(path))
    except ModelFileError as exc:
        raise ConfigError(str(exc)) from None
    except OSError as exc:
        raise ConfigError(f"cannot read {str(path)!r} ({exc.strerror or exc})") from None


# ---------------------------------------------------------------------- run CSVs
#: columns that are measured times, so differ between two runs of the same spec
TIMING_COLUMNS = ["iteration_time", "run_time", "cpu_time", "wall_time", "cpu_per_decision"]


def is_timing_column(name: str) -> bool:
    """Measured durations (``*_time``, e.g. an agent's ``refit_time``; ``cpu_per_decision``, CPU
    seconds over team steps) and the report's statistics of them (``wall_time_mean``, ``_lo``,
    ``_hi``): they differ between two runs of the same spec,
    every other column is reproducible."""
    base = re.sub(r"_(mean|lo|hi|std|iqm)$", "", name)
    return base in TIMING_COLUMNS or base.endswith("_time") or base.endswith("_seconds")


#: the columns that name the run
RUN_COLUMNS = ["game", "env", "algo", "seed", "run_seed", "spec_hash"]
#: columns every run CSV has, with a value in every row (the learners have no dataset_size)
REQUIRED_COLUMNS = [*RUN_COLUMNS, *SHARED_KEYS, "wall_time", "run_time", "cpu_time", "timesteps_budget",
                    "n_iterations"]
#: evaluation columns of the final row, each with a value when its episodes were played
EPISODE_COLUMNS = {"eval": ["eval_success_rate", "eval_episodes", "eval_reward", "eval_length"],
                   "plan": ["plan_success_rate", "plan_episodes", "plan_reward", "plan_length"]}


class DamagedRunFile(ValueError):
    """A run CSV that does not verify (:func:`verify_run_csv`): the message says what is wrong."""


def checksum_path(path: pathlib.Path) -> pathlib.Path:
    """The file beside a run CSV that records its SHA-256 and row count (``seed3.csv.sha256``)."""
    return path.with_name(path.name + ".sha256")


def write_run_csv(path: pathlib.Path, records: list[dict[str, Any]]) -> None:
    """The run's CSV, then its checksum record (SHA-256 of the bytes, and the row count), each
    written atomically: a reader that finds them disagree knows the CSV is not the one recorded."""
    import pandas as pd

    text = pd.DataFrame.from_records(records).to_csv(index=False)
    atomic_write_text(path, text)
    atomic_write_text(checksum_path(path), f"{hashlib.sha256(text.encode('utf-8')).hexdigest()}  {len(records)}\n")


#: the bounds of a run's files: a CSV (the run of record's longest is tens of kB: docs/reliability.md)
#: and its checksum record (one line)
MAX_RUN_CSV_BYTES = 64 * 2**20
MAX_CHECKSUM_BYTES = 1024


def _read_bounded(path: pathlib.Path, limit: int, what: str) -> bytes:
    try:
        with open(path, "rb") as fh:
            raw = fh.read(limit + 1)
    except OSError as exc:
        raise DamagedRunFile(f"{path}: {what} cannot be read ({exc.strerror or exc})") from None
    if len(raw) > limit:
        raise DamagedRunFile(f"{path}: {what} is over the limit of {limit:,} bytes")
    return raw


def verify_run_csv(path: pathlib.Path, spec: RunSpec | None = None) -> "Any":
    """The run CSV at ``path`` as a DataFrame, or a :class:`DamagedRunFile` that names what is
    wrong: no checksum record beside it (a CSV without one is not complete: its run is redone),
    bytes or a row count that disagree with that record, bytes that are not a CSV, a missing
    column, a missing value, iterations that are not ``1..n_iterations``, a ``spec_hash`` of
    another spec, a run that stops short of its spec's budget (or, for a planner, of its
    iterations), or a final row without the evaluation its spec asked for."""
    import pandas as pd

    path = pathlib.Path(path)
    raw = _read_bounded(path, MAX_RUN_CSV_BYTES, "the CSV")
    record = checksum_path(path)
    if not record.is_file():
        raise DamagedRunFile(f"{path}: no checksum record {record.name} beside it, so it is not known to be whole")
    stored = _read_bounded(record, MAX_CHECKSUM_BYTES, "its checksum record")  # its own error, naming the limit
    try:
        digest, rows = stored.decode("utf-8").split()
        rows = int(rows)
    except (ValueError, UnicodeDecodeError):
        raise DamagedRunFile(f"{path}: its checksum record {record.name} is damaged") from None
    if hashlib.sha256(raw).hexdigest() != digest:
        raise DamagedRunFile(f"{path}: its bytes do not match its checksum record (changed or cut)")
    try:
        # spec_hash is hex text: unread as a string, "79738644842575e1" parses as the float 7.97e+16
        frame = pd.read_csv(io.StringIO(raw.decode("utf-8")), dtype={"spec_hash": str})
    except (UnicodeDecodeError, ValueError, pd.errors.ParserError) as exc:
        reason = " ".join(str(exc).split())[:80]  # one line: pandas' messages end in a newline
        raise DamagedRunFile(f"{path}: not a readable CSV ({type(exc).__name__}: {reason})") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in frame]
    if frame.empty or missing:
        raise DamagedRunFile(f"{path}: {'no rows' if frame.empty else f'no column {missing[0]!r}'}")
    if len(frame) != rows:
        raise DamagedRunFile(f"{path}: it has {len(frame)} rows, its checksum record says {rows}")
    empty = [c for c in REQUIRED_COLUMNS if frame[c].isna().any()]
    if empty:
        raise DamagedRunFile(f"{path}: a missing value in column {empty[0]!r} (a cut row?)")
    try:
        n = int(frame["n_iterations"].iloc[0])
        iterations_ok = (frame["n_iterations"] == n).all() and list(frame["iteration"]) == list(range(1, n + 1))
    except (TypeError, ValueError, OverflowError):
        n, iterations_ok = 0, False
    if not iterations_ok:
        raise DamagedRunFile(f"{path}: its iterations are not 1..n_iterations")
    if spec is not None:
        if not (frame["spec_hash"].astype(str) == spec.spec_hash()).all():
            ran = sorted(set(frame["env"].astype(str))) if "env" in frame else []
            if ran and ran != [spec.env]:  # e.g. qcp/DoorPassing-v0's runs, the door is qcp/DoorPassing-v1 now
                raise DamagedRunFile(f"{path}: made for the game {ran[0]!r}, this run's is {spec.env!r} (another "
                                     "game, or a new version of it: redone)")
            raise DamagedRunFile(f"{path}: made from another configuration (spec_hash)")
        short = _short_of_spec(frame, spec)
        if short:
            raise DamagedRunFile(f"{path}: {short}")
        # every agent plays greedy episodes; only planners play searched ones (their columns exist then)
        wanted = (EPISODE_COLUMNS["eval"] if spec.eval_episodes > 0 else []) + (
            EPISODE_COLUMNS["plan"] if spec.plan_episodes > 0 and "plan_success_rate" in frame else [])
        last = frame.iloc[-1]
        if any(c not in frame or pd.isna(last[c]) for c in wanted):
            raise DamagedRunFile(f"{path}: its final row lacks the evaluation episodes its spec asks for")
    return frame


def _short_of_spec(frame: Any, spec: RunSpec) -> str | None:
    """Why a run's rows are not the whole run its spec asks for (None when they are): its budget
    (``timesteps``, else iterations x ``timesteps_per_iteration`` or the planner's ``policy_steps``),
    reached by its final row, and a planner's (a spec sized by iterations alone) ``iterations`` rows."""
    per = spec.timesteps_per_iteration or spec.hyperparameters.get("policy_steps")
    budget = spec.timesteps if spec.timesteps is not None else (
        spec.iterations * per if spec.iterations is not None and isinstance(per, int) else None)
    try:
        recorded, reached = int(frame["timesteps_budget"].iloc[-1]), int(frame["timesteps"].iloc[-1])
    except (TypeError, ValueError, OverflowError):
        return "its timesteps are not whole numbers"
    if budget is not None and recorded != budget:
        return f"its budget is {recorded} timesteps, its spec's {budget}"
    if reached < recorded:
        return f"it ends at {reached} of its {recorded} timesteps (cut short)"
    if spec.timesteps is None and spec.timesteps_per_iteration is None and spec.iterations is not None \
            and len(frame) != spec.iterations:
        return f"it has {len(frame)} iterations, its spec {spec.iterations}"
    return None


def run_is_complete(spec: RunSpec, out: pathlib.Path) -> bool:
    """A run is done when its CSV exists and verifies against this very spec (:func:`verify_run_csv`)."""
    return run_problem(spec, out) is None


def run_problem(spec: RunSpec, out: pathlib.Path) -> str | None:
    """Why the run's CSV does not count as done (``"missing"`` or what is damaged), else None."""
    path = spec.csv_path(out)
    if not path.is_file():
        return "missing"
    try:
        verify_run_csv(path, spec)
    except DamagedRunFile as exc:
        return str(exc)
    return None


__all__ = ["atomic_write_bytes", "atomic_write_text", "remove_stale_temp_files", "check_output_dir",
           "TIMING_COLUMNS", "is_timing_column", "DamagedRunFile", "checksum_path", "write_run_csv", "verify_run_csv",
           "read_json", "MAX_RUN_CSV_BYTES",
           "run_problem", "run_is_complete"]
