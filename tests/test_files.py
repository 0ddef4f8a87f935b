"""The files eval and train write (eval.files): modes that follow the umask, and run CSVs that
do not verify once damaged."""

from __future__ import annotations

import os
import shutil
import stat

import pytest

from eval.configs import load_experiment
from eval.files import DamagedRunFile, atomic_write_text, checksum_path, verify_run_csv
from eval.runs import plan_runs
from helpers import RUN_CSV_DAMAGE, damage_run_csv


def test_written_files_follow_the_umask(tmp_path):
    for umask, mode in ((0o022, 0o644), (0o027, 0o640), (0o002, 0o664)):
        old = os.umask(umask)
        try:
            atomic_write_text(tmp_path / f"{umask:o}.csv", "a,b\n")
        finally:
            os.umask(old)
        assert stat.S_IMODE((tmp_path / f"{umask:o}.csv").stat().st_mode) == mode, f"umask {umask:o}"


@pytest.mark.slow
@pytest.mark.parametrize("how", RUN_CSV_DAMAGE)
@pytest.mark.parametrize("with_record", [True, False], ids=["checksum", "contents-only"])
def test_a_damaged_run_csv_does_not_verify(quick, tmp_path, how, with_record):
    config = load_experiment(quick=True)
    spec = next(s for s in plan_runs(config, algorithms=["qcp"], games=["door"]) if s.seed == 101)
    path = tmp_path / "seed101.csv"
    shutil.copy(spec.csv_path(quick), path)
    shutil.copy(checksum_path(spec.csv_path(quick)), checksum_path(path))
    assert len(verify_run_csv(path, spec)) == config["games"]["door"]["iterations"]
    if not with_record:  # a CSV without its checksum record is never complete: its run is redone
        checksum_path(path).unlink()
    damage_run_csv(path, how)
    with pytest.raises(DamagedRunFile, match="seed101.csv" if with_record else "seed101.csv: no checksum record"):
        verify_run_csv(path, spec)


def test_an_unparsable_run_csv_is_one_line_naming_it(tmp_path):
    """pandas' tokenizer messages end in a newline; the error quotes them on one line."""
    import hashlib

    path = tmp_path / "seed0.csv"
    raw = b"iteration,timesteps\n1,2\n3,4,5\n"  # a row with one field too many
    path.write_bytes(raw)
    checksum_path(path).write_text(f"{hashlib.sha256(raw).hexdigest()} 2\n")
    with pytest.raises(DamagedRunFile) as info:
        verify_run_csv(path)
    message = str(info.value)
    assert "seed0.csv: not a readable CSV (ParserError" in message and "\n" not in message, message


def test_timing_columns_are_the_measured_durations_and_only_those():
    from eval.files import is_timing_column

    for name in ("wall_time", "cpu_time", "refit_time", "cpu_seconds", "wall_time_mean", "cpu_per_decision",
                 "cpu_per_decision_lo"):
        assert is_timing_column(name), name
    for name in ("final_reward", "success", "expanded_states", "transitions_per_decision", "timesteps", "states_ratio"):
        assert not is_timing_column(name), name
