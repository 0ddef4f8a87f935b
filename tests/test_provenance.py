"""What experiment.json records of what produced a result (eval.provenance)."""

from __future__ import annotations

import subprocess

from eval.provenance import provenance
from helpers import ROOT


def test_provenance_records_versions_and_the_commit():
    import gymnasium
    import stable_baselines3

    p = provenance()
    assert p["versions"]["gymnasium"] == gymnasium.__version__
    assert p["versions"]["stable-baselines3"] == stable_baselines3.__version__
    assert set(p["versions"]) == {"qcp-bench", "numpy", "gymnasium", "pettingzoo", "stable-baselines3", "torch",
                                  "scikit-learn", "pybullet"}
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode == 0:  # the tests run from a checkout
        assert p["git_commit"] == head.stdout.strip() and isinstance(p["git_dirty"], bool)
