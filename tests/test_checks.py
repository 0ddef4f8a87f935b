"""qcp_envs.checks, the one module of general validators: each validator returns the canonical
value or a ValueError that names the argument, what it got and what is allowed. The outputs' name
rule, eval.configs.check_file_name, left it (issue 37: it is eval's and train's, not a game's)."""

from __future__ import annotations

import numpy as np
import pytest

from eval.configs import check_file_name
from qcp_envs.checks import (check_choice, check_positive_float, check_positive_int, check_probability, check_range,
                             check_seed, reject_unknown)


def test_valid_values_come_back_in_their_canonical_type():
    assert check_probability("p", np.float32(0.25)) == 0.25 and type(check_probability("p", 1)) is float
    assert check_positive_int("n", np.int64(3)) == 3 and type(check_positive_int("n", np.int64(3))) is int
    assert check_positive_int("n", 0, minimum=0) == 0
    assert check_positive_float("x", 2) == 2.0 and check_positive_float("x", 0, allow_zero=True) == 0.0
    assert check_range("r", (0.5, 1), 0.0) == (0.5, 1.0)
    assert check_choice("mode", "a", ("a", "b")) == "a"
    assert check_seed(None) is None and check_seed(np.int64(7)) == 7
    assert check_file_name("game", "door-v0.1") == "door-v0.1"


@pytest.mark.parametrize("call, message", [
    (lambda: check_probability("eps", 1.5), r"eps must be a probability in \[0, 1\], got 1.5"),
    (lambda: check_probability("eps", "0.5"), r"eps must be a probability in \[0, 1\], got '0.5'"),
    (lambda: check_probability("eps", True), "eps must be a probability"),
    (lambda: check_positive_int("n", 2.0), "n must be an integer >= 1, got 2.0"),
    (lambda: check_positive_int("n", True), "n must be an integer >= 1, got True"),
    (lambda: check_positive_float("x", 0), "x must be a positive number, got 0"),
    (lambda: check_positive_float("x", float("nan")), "x must be a positive number"),
    (lambda: check_positive_float("x", -1, allow_zero=True), "x must be a non-negative number, got -1"),
    (lambda: check_range("r", (2, 1), 0.0), r"r must be a pair \(low, high\) with 0.0 <= low <= high"),
    (lambda: check_range("r", 3, 0.0), r"r must be a pair \(low, high\) of numbers"),
    (lambda: check_choice("mode", "c", ("a", "b"), {"a": "first"}), r"mode must be one of 'a' \(first\), 'b'; got 'c'"),
    (lambda: check_seed(-1), "seed must be a non-negative integer or None, got -1"),
    (lambda: check_file_name("game", "../x"), "game must be a plain name"),
    (lambda: reject_unknown(["horizn"], ["horizon", "gamma"], "keyword {key!r}"),
     "unknown keyword 'horizn'. Did you mean 'horizon'. Accepted: gamma, horizon"),
])
def test_bad_values_are_named_with_what_is_allowed(call, message):
    with pytest.raises(ValueError, match=message):
        call()


def test_the_file_name_check_s_old_place_says_where_it_went():
    with pytest.raises(ImportError, match="from eval.configs import check_file_name"):
        from qcp_envs.checks import check_file_name  # noqa: F401
