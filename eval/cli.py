"""What ``train`` and ``eval`` share as command lines: the name they run under and one-line errors.

A user who typed ``qcp-train`` reads errors named ``qcp-train``, one who typed ``python -m train``
reads ``python -m train``; an error is the one line that matters with a pointer to ``--help``,
not argparse's usage block first. Imports nothing heavy (``--help`` loads no game)."""

from __future__ import annotations

import argparse
import os
import sys


def command_name(module: str, script: str) -> str:
    """``script`` (e.g. ``qcp-train``) when this process runs as that installed command, else
    ``python -m <module>``: in-process callers and ``python -m`` get the module form."""
    ran = os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else ""
    return script if ran in (script, f"{script}.exe") else f"python -m {module}"


class OneLineErrorParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line: ``PROG: error: MESSAGE (PROG --help ...)``,
    exit status 2 as argparse's. Subcommands made by ``add_subparsers`` are of this class too."""

    def error(self, message: str):  # noqa: D401 - argparse's hook
        message = " ".join(str(message).split())  # one line, whatever the message held
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")
