"""Ctrl-C for the command lines (``python -m eval``, ``qcp-train``): any number of them give one line
and exit 130.

The first SIGINT raises KeyboardInterrupt (a sweep stops keeping its finished runs; a training run
saves what it completed); every later one is ignored by the kernel, also while workers stop and the
interpreter exits, so that a second Ctrl-C a few milliseconds later cannot cut a save short, print
a traceback or kill the process by the signal.
"""

from __future__ import annotations

import contextlib
import signal
from typing import Iterator


_came = False  # whether the guard's first Ctrl-C came, in the latest guarded block


def _first_ctrl_c_only(signum, frame) -> None:
    global _came
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _came = True
    raise KeyboardInterrupt


def ctrl_c_came() -> bool:
    """Whether the guard's first Ctrl-C came. A KeyboardInterrupt raised while numba's dispatcher
    runs can reach the caller as a SystemError ("returned a result with an exception set"): the
    command lines then treat that error as the Ctrl-C it is."""
    return _came


@contextlib.contextmanager
def first_ctrl_c_only() -> Iterator[None]:
    """Within the block, the first Ctrl-C raises KeyboardInterrupt and the later ones are ignored.
    Where SIGINT is already ignored, or off the main thread, nothing changes; after the block a
    caller in-process (a test) gets Python's handler back, unless a Ctrl-C came (then it stays
    ignored, as the process is on its way out)."""
    global _came
    installed, _came = False, False
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        try:
            signal.signal(signal.SIGINT, _first_ctrl_c_only)
            installed = True
        except ValueError:  # not the main thread: Python's own handler stays
            pass
    try:
        yield
    finally:
        if installed and signal.getsignal(signal.SIGINT) is _first_ctrl_c_only:
            signal.signal(signal.SIGINT, signal.default_int_handler)
