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
    base = gym.spec("qcp/DoorPassing-v0")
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
