"""What produced a result, for experiment.json: the Python and package versions and the git
commit of the qcp-bench checkout."""

from __future__ import annotations

import pathlib
from typing import Any

#: the distributions whose versions experiment.json records
PROVENANCE_PACKAGES = ("qcp-bench", "numpy", "gymnasium", "pettingzoo", "stable-baselines3", "torch", "scikit-learn",
                       "pybullet")


def provenance() -> dict[str, Any]:
    """What produced a result: Python and package versions (None when not installed) and, when
    qcp-bench runs from a git checkout, its commit (``git rev-parse HEAD``; None otherwise, e.g.
    from a wheel) and whether the checkout had uncommitted changes."""
    import platform
    import subprocess
    from importlib.metadata import PackageNotFoundError, version

    versions: dict[str, str | None] = {}
    for name in PROVENANCE_PACKAGES:
        try:
            versions[name] = version(name)
        except PackageNotFoundError:
            versions[name] = None
    source = pathlib.Path(__file__).resolve().parent.parent  # the checkout when eval/ is not installed

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(source), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    top = git("rev-parse", "--show-toplevel")
    in_checkout = top is not None and pathlib.Path(top).resolve() == source  # not a site-packages inside a repo
    commit = git("rev-parse", "HEAD") if in_checkout else None
    dirty = bool(git("status", "--porcelain", "--untracked-files=no")) if commit else None
    record = {"python": platform.python_version(), "versions": versions, "git_commit": commit, "git_dirty": dirty}
    if commit is None:
        record["git_commit_note"] = ("qcp-bench was not run from a git checkout (e.g. installed from a wheel): "
                                     "versions['qcp-bench'] names the release")
    return record


__all__ = ["PROVENANCE_PACKAGES", "provenance"]
