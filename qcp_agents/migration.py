"""Keywords of earlier releases (before issue 25): where each setting is now, the knobs that were
removed, and the translation of an earlier planner's keywords into today's for the same behaviour
(used for the error messages, for format-2 model files and for old experiment files)."""

from __future__ import annotations

import difflib
from typing import Any, Iterable

#: an earlier keyword -> (the settings object it moved into, or None for a flat keyword; its name there)
KEYWORD_MOVES: dict[str, tuple[str | None, str]] = {
    "n_steps": (None, "policy_steps"), "learning_rate": (None, "alpha"),
    "rollout_length": ("rollout", "length"), "rollout_tail": ("rollout", "tail"),
    **{key: ("learning", key) for key in ("samples", "target", "refit", "learn_values")},
    **{key: ("admission", key) for key in
       ("threshold", "lambda_schedule", "lambda_growth", "lambda_max", "random_admission", "delta")},
}
#: knobs removed because no measurement supported them (CHANGELOG.md): keyword -> its fixed value
REMOVED_KEYWORDS = {"tree_epsilon": 0.0, "prior_weight": 1.0, "relabel": True, "execute": "search"}
#: values of kept keywords that were removed for the same reason
REMOVED_VALUES = {"samples": "best", "rollout_length": 0}
#: the class defaults that changed with the keywords: an earlier release's planner, built with none
#: of these given, ran with these values
EARLIER_DEFAULTS = {"n_simulations": 24, "learning": {"refit": "iteration"}}


def where_now(key: str) -> str:
    """Where an earlier keyword's setting is now, as a user writes it."""
    group, name = KEYWORD_MOVES[key]
    return name if group is None else f"{group}={{{name!r}: ...}}"


def upgrade_keywords(keywords: dict[str, Any], pin_earlier_defaults: bool = False) -> dict[str, Any]:
    """An earlier release's planner keywords (a YAML layer of an old experiment file, a format-2
    file's settings) in today's names, for the same behaviour: ``n_steps`` to ``policy_steps``,
    ``refit`` into ``learning``, ... ; a removed knob at its fixed value is dropped, at any other
    value (or a removed value of a kept keyword) a ValueError. ``pin_earlier_defaults`` adds
    :data:`EARLIER_DEFAULTS` under them, for the keywords that changed default (for a complete
    set of a planner's keywords, not one layer)."""
    upgraded: dict[str, Any] = {}
    for key, value in keywords.items():
        if key in REMOVED_KEYWORDS:
            if value != REMOVED_KEYWORDS[key]:
                raise ValueError(f"{key}={value!r}: a removed setting (only {REMOVED_KEYWORDS[key]!r} is left; "
                                 "CHANGELOG.md)")
            continue
        if key in REMOVED_VALUES and value == REMOVED_VALUES[key]:
            raise ValueError(f"{key}={value!r}: a removed setting (CHANGELOG.md)")
        group, name = KEYWORD_MOVES.get(key, (None, key))
        if group is None:
            upgraded[name] = value
        else:
            upgraded.setdefault(group, {})[name] = value
    if pin_earlier_defaults:
        for key, value in EARLIER_DEFAULTS.items():
            upgraded[key] = {**value, **upgraded.get(key, {})} if isinstance(value, dict) else upgraded.get(key, value)
    return upgraded


def moved_keywords_message(owner: str, keywords: Iterable[str], accepted: Iterable[str]) -> str:
    """The message for keywords ``owner`` does not take: where a moved one went, that a removed one
    is gone (and its fixed value), close matches among ``accepted`` for the rest."""
    accepted = sorted(set(accepted))
    lines = []
    for key in keywords:
        if key in KEYWORD_MOVES:
            lines.append(f"{key!r} is now {where_now(key)}")
        elif key in REMOVED_KEYWORDS:
            lines.append(f"{key!r} was removed (no measurement supported another value than "
                         f"{REMOVED_KEYWORDS[key]!r}, which is now fixed; CHANGELOG.md)")
        else:
            close = difflib.get_close_matches(key, accepted, n=3)
            lines.append(f"unknown keyword {key!r}" + (f" (did you mean {', '.join(map(repr, close))}?)" if close else ""))
    return f"{owner}: {'; '.join(lines)}. Accepted: {', '.join(accepted)}"


__all__ = ["KEYWORD_MOVES", "REMOVED_KEYWORDS", "REMOVED_VALUES", "EARLIER_DEFAULTS", "where_now", "upgrade_keywords",
           "moved_keywords_message"]
