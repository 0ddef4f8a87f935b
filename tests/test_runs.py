"""One run (eval.runs): its spec's hash follows the game itself, not only its id."""

from __future__ import annotations

import gymnasium as gym
import pytest

from eval.files import run_is_complete, write_run_csv
from eval.runs import RunSpec, game_fingerprint, run_one


@pytest.mark.slow
def test_a_game_changed_under_the_same_id_is_not_resumed(tmp_path):
    """A run's CSV records the game's fingerprint: after the game behind an id changes (a new release,
    an edited scenario), its finished runs are redone, not mixed into the new results."""
    game_id = "qcp/DoorPassingFingerprintTest-v0"
    base = gym.spec("qcp/DoorPassing-v1")
    try:
        gym.register(game_id, entry_point=base.entry_point, kwargs={"start_rows": 1})
        spec = RunSpec("door", game_id, "vanilla-uct", 0, 1, None, None,
                       {"policy_steps": 1, "n_simulations": 1, "rollout": {"length": 1}})
        write_run_csv(spec.csv_path(tmp_path), run_one(spec)["records"])
        assert run_is_complete(spec, tmp_path)
        gym.registry.pop(game_id)
        gym.register(game_id, entry_point=base.entry_point, kwargs={"start_rows": 2})  # the game changes
        game_fingerprint.cache_clear()  # (a new process would compute it afresh)
        assert not run_is_complete(spec, tmp_path)
    finally:
        gym.registry.pop(game_id, None)
        game_fingerprint.cache_clear()


_THREADS_PROBE = """
import json, numpy, torch, numba
from threadpoolctl import threadpool_info
from eval.runs import limit_threads
n = limit_threads()
print(json.dumps({"n": n, "pools": sorted({p["num_threads"] for p in threadpool_info()}),
                  "torch": torch.get_num_threads(), "numba": numba.get_num_threads()}))
"""


@pytest.mark.parametrize("given, expected", [(None, 1), ("2", 2)])
def test_a_run_holds_every_thread_pool_to_its_threads(given, expected):
    """One thread per run by default (BLAS and OpenMP already loaded, torch, numba); QCP_THREADS
    gives a run more."""
    import json
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k not in ("QCP_THREADS", "OMP_NUM_THREADS", "NUMBA_NUM_THREADS")}
    if given is not None:
        env["QCP_THREADS"] = given
    out = subprocess.run([sys.executable, "-c", _THREADS_PROBE], env=env, capture_output=True, text=True,
                         check=True, timeout=120).stdout
    got = json.loads(out.strip().splitlines()[-1])
    assert got["n"] == expected and got["pools"] == [expected] and got["torch"] == expected
    assert got["numba"] == min(expected, os.cpu_count())


def test_a_bad_thread_count_is_refused_with_what_is_allowed(monkeypatch):
    from eval.configs import ConfigError
    from eval.runs import limit_threads

    monkeypatch.setenv("QCP_THREADS", "0")
    with pytest.raises(ConfigError, match="QCP_THREADS must be a whole number >= 1, got 0"):
        limit_threads()
