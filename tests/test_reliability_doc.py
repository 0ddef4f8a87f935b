"""docs/reliability.md states each guarantee with the test that checks it (issue 38 item 8): every
row of its guarantee tables cites at least one test as ``tests/FILE.py::NAME``, and every test or
test file it cites exists."""

from __future__ import annotations

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parent.parent
DOC = ROOT / "docs" / "reliability.md"
CITATION = re.compile(r"`(tests/[\w/]+\.py)(?:::(test_\w+))?")


def _guarantee_rows() -> list[str]:
    """The body rows of each table whose header is ``| guarantee | test |``."""
    rows, inside = [], False
    for line in DOC.read_text().splitlines():
        if line.startswith("| guarantee | test |"):
            inside = True
        elif inside and line.startswith("| ---"):
            continue
        elif inside and line.startswith("|"):
            rows.append(line)
        else:
            inside = False
    return rows


def test_every_guarantee_names_a_test_that_exists():
    rows = _guarantee_rows()
    assert len(rows) > 30
    for row in rows:
        cited = CITATION.findall(row.rsplit(" | ", 1)[-1])
        assert any(name for _, name in cited), f"a guarantee without a test::name: {row[:120]}"
        for file, name in cited:
            path = ROOT / file
            assert path.is_file(), f"{file} does not exist (cited in: {row[:80]})"
            if name:
                assert re.search(rf"^(async )?def {name}\(", path.read_text(), re.M), f"{file}::{name} does not exist"


def test_every_test_name_in_the_doc_is_qualified_by_its_file():
    bare = re.findall(r"(?<![:/\w])`(test_\w+)", DOC.read_text())
    assert not bare, f"cite tests as tests/FILE.py::NAME: {bare}"
