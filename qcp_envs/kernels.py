"""Compiled kernels for the games' hot loops, when numba is installed.

Each game keeps its numpy implementation as the reference (``dynamics_numpy``) and the tests
check the compiled kernel against it. Without numba, :func:`njit` returns the function unchanged
and marked as not compiled, and the games use their numpy path.
"""

from __future__ import annotations

from typing import Callable

try:  # pragma: no cover - exercised where numba is (or is not) installed
    import numba
except ImportError:  # pragma: no cover
    numba = None


def njit(func: Callable) -> Callable:
    """``numba.njit(cache=True)`` of ``func`` with ``compiled = True``, or ``func`` itself with
    ``compiled = False`` when numba is missing."""
    if numba is None:
        func.compiled = False
        return func
    compiled = numba.njit(cache=True, nogil=True)(func)
    compiled.compiled = True
    return compiled
