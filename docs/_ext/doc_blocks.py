"""The code blocks of the docs' markdown pages: the one extractor that the docs build
(docs/conf.py, the example game's env card) and the tests (tests/helpers.py) share."""

from __future__ import annotations

import pathlib
import re
import textwrap
from dataclasses import dataclass

ROOT = pathlib.Path(__file__).resolve().parent.parent.parent
_FENCE = re.compile(r"^(?P<indent>[ \t]*)```python[ \t]*\n(?P<body>.*?)^(?P=indent)```[ \t]*$", re.S | re.M)
_MODULE_HEADER = re.compile(r"#\s*(?P<name>[A-Za-z_]\w*)\.py\b")


#: a shell block's fence languages, and the markers on the line before a fence (an HTML comment:
#: GitHub and MyST show nothing): run it (the default tier from the checkout, the slow tier from the
#: installed wheel), run it in the slow tier only (it takes minutes), or do not, saying why
SHELL_LANGUAGES = ("bash", "sh", "shell", "console")
_SHELL_FENCE = re.compile(r"^(?P<indent>[ \t]*)```(?P<lang>[A-Za-z]+)[ \t]*\n(?P<body>.*?)^(?P=indent)```[ \t]*$", re.S | re.M)
MARKER = re.compile(r"^[ \t]*<!--[ \t]*(?P<marker>run|run: slow|not run:[^>]*\S)[ \t]*-->[ \t]*$")
RUN, RUN_SLOW = "run", "run: slow"


@dataclass(frozen=True)
class Block:
    path: pathlib.Path
    line: int
    code: str
    lang: str = "python"
    marker: str | None = None  # "run", "run: slow", "not run: why" or None (unmarked)

    @property
    def module_name(self) -> str | None:
        """``name`` when the block is a file (its first line is ``# name.py ...``), else None."""
        first = self.code.lstrip().splitlines()[0] if self.code.strip() else ""
        match = _MODULE_HEADER.match(first)
        return match.group("name") if match else None

    @property
    def id(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def python_blocks(path: pathlib.Path) -> list[Block]:
    """Every ```python block of a markdown file (indented ones, inside lists, dedented)."""
    text = path.read_text(encoding="utf-8")
    return [Block(path, text.count("\n", 0, m.start()) + 2, textwrap.dedent(m.group("body")))
            for m in _FENCE.finditer(text)]


def shell_blocks(path: pathlib.Path) -> list[Block]:
    """Every shell block (```bash, sh, shell, console) of a markdown file, with the marker on the
    line before its fence (None when that line is no marker)."""
    text = path.read_text(encoding="utf-8")
    blocks = []
    for m in _SHELL_FENCE.finditer(text):
        if m.group("lang") not in SHELL_LANGUAGES:
            continue
        before = text[:m.start()].rstrip("\n").rsplit("\n", 1)[-1]
        marker = MARKER.match(before)
        blocks.append(Block(path, text.count("\n", 0, m.start()) + 2, textwrap.dedent(m.group("body")),
                            m.group("lang"), marker.group("marker") if marker else None))
    return blocks


def write_module_blocks(path: pathlib.Path, folder: pathlib.Path) -> list[str]:
    """Write the file blocks of a markdown file into ``folder``; return their module names."""
    names = []
    for block in python_blocks(path):
        if block.module_name:
            (folder / f"{block.module_name}.py").write_text(block.code, encoding="utf-8")
            names.append(block.module_name)
    return names
