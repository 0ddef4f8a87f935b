"""The command lines' errors: one line, named after the command the user typed (``qcp-train`` /
``qcp-eval`` as installed, ``python -m train`` / ``python -m eval`` otherwise), with a pointer to
``--help``, exit status 2, and no usage block before it."""

from __future__ import annotations

import subprocess
import sys

import pytest

from helpers import ROOT, SUBPROCESS_ENV

BAD = {
    "train": (["--algo", "nope", "--env", "qcp/CoopNav-3-v0"], "unknown algorithm 'nope'"),
    "eval": (["paper", "--workers", "many"], "argument --workers: invalid int value: 'many'"),
}


def _one_line(err: str, prog: str, words: str) -> None:
    lines = err.splitlines()
    assert len(lines) == 1 and "usage:" not in err, err[-2000:]
    assert lines[0].startswith(f"{prog}: error: {words}") and lines[0].endswith(f"(see {prog} --help)"), lines[0]


def _main(module: str):
    if module == "train":
        from train.__main__ import main
    else:
        from eval.__main__ import main
    return main


@pytest.mark.parametrize("module,script", [("train", "qcp-train"), ("eval", "qcp-eval")])
def test_an_error_is_one_line_named_after_the_installed_command(module, script, monkeypatch, capsys):
    argv, words = BAD[module]
    monkeypatch.setattr(sys, "argv", [f"/somewhere/bin/{script}", *argv])
    with pytest.raises(SystemExit) as exit_:
        _main(module)(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    prog = script if module == "train" else f"{script} paper"  # a subcommand's own error names it
    _one_line(err, prog, words)


@pytest.mark.parametrize("module", ["train", "eval"])
def test_an_error_is_one_line_named_python_m_when_run_so(module):
    argv, words = BAD[module]
    proc = subprocess.run([sys.executable, "-m", module, *argv], capture_output=True, text=True, cwd=str(ROOT),
                          env=SUBPROCESS_ENV, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    prog = f"python -m {module}" + (" paper" if module == "eval" else "")
    _one_line(proc.stderr, prog, words)


def test_a_message_of_several_lines_becomes_one(capsys):
    from eval.cli import OneLineErrorParser

    with pytest.raises(SystemExit):
        OneLineErrorParser(prog="qcp-eval").error("first line\n  second line\n")
    assert capsys.readouterr().err == "qcp-eval: error: first line second line (see qcp-eval --help)\n"
