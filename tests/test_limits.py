"""Each limit of docs/reliability.md's "Bounded reads" table, one past it: refused with one error
naming the file and the limit, before anything of that size is read or allocated (the big files
are sparse: their size is declared, not written)."""

from __future__ import annotations

import io
import struct
import zipfile

import numpy as np
import pytest

import qcp_envs  # noqa: F401  (registers the games)
from qcp_agents import QCP
from qcp_agents.serialization import (MAX_ARRAY_DIMS, MAX_FILE_BYTES, MAX_MEMBER_BYTES, MAX_MEMBERS,
                                      MAX_UNPACKED_BYTES, ModelFileError, read_arrays)


def _zip(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as archive:
        for name, content in members.items():
            archive.writestr(name, content)
    return buf.getvalue()


def _declare_sizes(data: bytes, size: int) -> bytes:
    """``data`` (a zip) with every member's uncompressed size in its central directory set to ``size``."""
    out, start = bytearray(data), 0
    while (at := out.find(b"PK\x01\x02", start)) >= 0:
        struct.pack_into("<I", out, at + 24, size)
        start = at + 4
    return bytes(out)


def test_a_model_file_over_its_size_is_refused_unread(tmp_path):
    path = tmp_path / "huge.zip"
    with open(path, "wb") as fh:
        fh.truncate(MAX_FILE_BYTES + 1)  # sparse
    with pytest.raises(ModelFileError, match=rf"huge\.zip.*over the limit of {MAX_FILE_BYTES:,}"):
        QCP.load(path)


@pytest.mark.parametrize("members, declared, words", [
    (MAX_MEMBERS + 1, None, f"members, over the limit of {MAX_MEMBERS}"),
    (1, MAX_MEMBER_BYTES + 1, f"over the limit of {MAX_MEMBER_BYTES:,}"),
    (3, (MAX_UNPACKED_BYTES // 3) + 1, f"unpacks to .* over the limit of {MAX_UNPACKED_BYTES:,}"),
], ids=["members", "one member", "all members"])
def test_a_model_files_members_are_bounded_by_what_they_declare(tmp_path, members, declared, words):
    data = _zip({f"m{i}": b"x" for i in range(members)})
    if declared is not None:
        data = _declare_sizes(data, declared)
    path = tmp_path / "bad.zip"
    path.write_bytes(data)
    with pytest.raises(ModelFileError, match=rf"bad\.zip.*{words}") as info:
        QCP.load(path)
    assert "\n" not in str(info.value)


def test_an_array_with_too_many_dimensions_is_refused():
    buf = io.BytesIO()
    np.savez(buf, a=np.zeros((1,) * (MAX_ARRAY_DIMS + 1)))
    with pytest.raises(ModelFileError, match=rf"m\.zip.*{MAX_ARRAY_DIMS + 1} dimensions, over the limit of {MAX_ARRAY_DIMS}"):
        read_arrays(buf.getvalue(), "m.zip")
    buf = io.BytesIO()
    np.savez(buf, a=np.zeros((1,) * MAX_ARRAY_DIMS))
    assert read_arrays(buf.getvalue(), "m.zip")["a"].ndim == MAX_ARRAY_DIMS


def test_a_config_file_over_its_bytes_or_depth_is_refused(tmp_path):
    from eval.configs import MAX_CONFIG_BYTES, MAX_CONFIG_DEPTH, ConfigError, load_config

    big = tmp_path / "big.yaml"
    big.write_text("a: " + "x" * MAX_CONFIG_BYTES + "\n")
    with pytest.raises(ConfigError, match=rf"big\.yaml.*over the limit of {MAX_CONFIG_BYTES:,} bytes"):
        load_config(big)
    deep = tmp_path / "deep.yaml"
    deep.write_text("a: " + "[" * (MAX_CONFIG_DEPTH + 1) + "]" * (MAX_CONFIG_DEPTH + 1) + "\n")
    with pytest.raises(ConfigError, match=rf"deep\.yaml.*deeper than {MAX_CONFIG_DEPTH} levels"):
        load_config(deep)


def test_a_run_csv_or_its_record_over_its_bytes_does_not_verify(tmp_path):
    from eval.files import MAX_CHECKSUM_BYTES, MAX_RUN_CSV_BYTES, DamagedRunFile, checksum_path, verify_run_csv

    path = tmp_path / "seed0.csv"
    with open(path, "wb") as fh:
        fh.truncate(MAX_RUN_CSV_BYTES + 1)  # sparse
    checksum_path(path).write_text(f"{'0' * 64}  3\n")
    with pytest.raises(DamagedRunFile, match=rf"seed0\.csv.*over the limit of {MAX_RUN_CSV_BYTES:,} bytes"):
        verify_run_csv(path)
    path.write_text("iteration\n1\n")
    checksum_path(path).write_text(" " * (MAX_CHECKSUM_BYTES + 1))
    with pytest.raises(DamagedRunFile, match=rf"seed0\.csv.*over the limit of {MAX_CHECKSUM_BYTES:,} bytes"):
        verify_run_csv(path)


def test_a_seed_range_is_bounded():
    from eval.configs import MAX_SEEDS, ConfigError, parse_seeds

    assert len(parse_seeds(f"0-{MAX_SEEDS - 1}")) == MAX_SEEDS
    with pytest.raises(ConfigError, match=f"more than {MAX_SEEDS:,} seeds"):
        parse_seeds(f"0-{MAX_SEEDS}")
