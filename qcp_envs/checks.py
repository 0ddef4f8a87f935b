"""The general argument validators of the packages, in one place, in the lowest layer so that
every package can use them. A rule whose meaning is a higher layer's lives there (the outputs'
plain folder names: :func:`eval.configs.check_file_name`).

Each returns the value in its canonical type or raises a ValueError that names the argument, what
it got and what is allowed, so a bad keyword never surfaces as a crash deep inside numpy, torch or
pybullet.
"""

from __future__ import annotations

import difflib
import inspect
import enum as _enum
from typing import Any, Callable, Iterable, TypeVar

import numpy as np

E = TypeVar("E", bound=_enum.Enum)


def excerpt(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters: an error quotes a value, never a whole file's
    worth of one (a long list, a string of megabytes, a structure shared by YAML aliases)."""
    import reprlib

    short = reprlib.Repr()
    short.maxlevel, short.maxstring, short.maxother, short.maxlist, short.maxdict = 3, limit, limit, 6, 6
    text = short.repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _number(name: str, value: Any, what: str) -> float:
    if isinstance(value, (bool, np.bool_, str, bytes)):  # float("0.5") would pass a string through
        raise ValueError(f"{name} must be {what}, got {excerpt(value)}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {what}, got {excerpt(value)}") from None


def check_probability(name: str, value: Any) -> float:
    """``value`` as a float in [0, 1]."""
    number = _number(name, value, "a probability in [0, 1]")
    if not 0.0 <= number <= 1.0:
        raise ValueError(f"{name} must be a probability in [0, 1], got {excerpt(value)}")
    return number


def check_positive_int(name: str, value: Any, minimum: int = 1) -> int:
    """``value`` as an int >= ``minimum`` (numpy integers included, bools not)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {excerpt(value)}")
    return int(value)


def check_positive_float(name: str, value: Any, allow_zero: bool = False) -> float:
    """``value`` as a finite float > 0 (>= 0 with ``allow_zero``)."""
    what = "a non-negative number" if allow_zero else "a positive number"
    number = _number(name, value, what)
    if not np.isfinite(number) or number < 0 or (number == 0 and not allow_zero):
        raise ValueError(f"{name} must be {what}, got {excerpt(value)}")
    return number


def check_range(name: str, value: Any, low_min: float) -> tuple[float, float]:
    """``value`` as a pair ``(low, high)`` of finite floats with ``low_min <= low <= high``."""
    try:
        low, high = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (low, high) of numbers, got {excerpt(value)}") from None
    if not (np.isfinite(low) and np.isfinite(high) and low_min <= low <= high):
        raise ValueError(f"{name} must be a pair (low, high) with {low_min} <= low <= high, got {excerpt(value)}")
    return low, high


def check_choice(name: str, value: Any, allowed: Iterable[Any], meanings: dict[Any, str] | None = None) -> Any:
    """``value`` if it is one of ``allowed``; the error lists them (with ``meanings`` if given)."""
    allowed = tuple(allowed)
    if value not in allowed:
        listed = ", ".join(f"{a!r} ({meanings[a]})" if meanings and a in meanings else repr(a) for a in allowed)
        raise ValueError(f"{name} must be one of {listed}; got {excerpt(value)}")
    return value


def check_enum(name: str, value: Any, enum: type[E]) -> E:
    """``value`` as a member of ``enum`` (the member itself or its value, e.g. ``"SameStep"``)."""
    if isinstance(value, enum):
        return value
    try:
        return enum(value)
    except ValueError:
        allowed = ", ".join(f"{enum.__name__}.{m.name} ({m.value!r})" for m in enum)
        raise ValueError(f"{name} must be one of {allowed}, got {excerpt(value)}") from None


def check_seed(seed: Any) -> int | None:
    """A seed as a Python int (numpy integers included) or None."""
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer or None, got {excerpt(seed)}")
    return int(seed)


def accepted_params(func: Callable, skip: Iterable[str] = ()) -> set[str]:
    """The keyword parameters of ``func`` (without ``self``, ``*args``, ``**kwargs`` and ``skip``)."""
    return {p for p in inspect.signature(func).parameters if p not in set(skip) | {"self", "args", "kwargs"}}


def reject_unknown(keys: Iterable[str], accepted: Iterable[str], what: str,
                   error: type[Exception] = ValueError) -> None:
    """``error`` for the first key not in ``accepted``: "unknown ``what``" (formatted with ``key``),
    the close matches and everything accepted."""
    accepted = sorted(accepted)
    for key in keys:
        if key not in accepted:
            close = difflib.get_close_matches(key, accepted, n=3) if isinstance(key, str) else []
            hint = f" Did you mean {', '.join(map(repr, close))}?" if close else ""
            shown = key if len(str(key)) <= 80 else f"{str(key)[:77]}..."  # a file's key may be megabytes
            raise error(f"unknown {what.format(key=shown)}.{hint} Accepted: {', '.join(accepted)}")


def __getattr__(name: str) -> Any:
    if name == "check_file_name":  # here until issue 37: the rule is the outputs' folders', not a game's
        raise ImportError("check_file_name moved to eval.configs (a name that becomes a folder of the outputs: game "
                          "keys, algorithm names, train's --name): `from eval.configs import check_file_name`")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
