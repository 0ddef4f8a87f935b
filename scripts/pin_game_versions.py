"""Pin the built-in ids in tests/data/game_versions.json (tests/test_versions.py checks them).

    python scripts/pin_game_versions.py               # add a pin for every built-in id that has none
    python scripts/pin_game_versions.py --update ID   # re-pin ID: only after bumping its version, or
                                                      # for a change that is not the game's (say why)

A pin that moved under the same id is never rewritten silently: bump the id to -vN+1, add a
version entry to the game, and pin the new id.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import re

import qcp_envs
from qcp_envs.versions import game_pin

PINS = pathlib.Path(__file__).resolve().parent.parent / "tests" / "data" / "game_versions.json"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--update", action="append", default=[], metavar="ID", help="re-pin this id")
    args = parser.parse_args(argv)
    doc = json.loads(PINS.read_text())
    for env_id in qcp_envs.BUILTIN_GAMES:
        if env_id not in doc["games"] or env_id in args.update:
            doc["games"][env_id] = game_pin(env_id)
            print(f"pinned {env_id}: {doc['games'][env_id]['model_digest']}")
    unknown = sorted(set(args.update) - set(qcp_envs.BUILTIN_GAMES))
    if unknown:
        parser.error(f"not a built-in id: {', '.join(unknown)}")
    text = json.dumps(doc, indent=2)  # a list of numbers on one line
    PINS.write_text(re.sub(r"\[\s+([^\[\]]*?)\s+\]", lambda m: "[" + " ".join(m.group(1).split()) + "]", text) + "\n")


if __name__ == "__main__":
    main()
