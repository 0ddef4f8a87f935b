"""The benchmark's metrics: one name, one meaning, for every algorithm that reports it.

Every algorithm's ``agent.history`` holds one dict per iteration (a planner's iteration of Alg. 1,
a learner's logging window of env steps) with the :data:`SHARED_KEYS`; a planner adds the
:data:`PLANNER_KEYS`. The definitions (also docs/metrics.md, the one page that defines them):

* ``timesteps``: executed team steps (env steps of the team env) so far;
* ``normalized_reward``: the mean team reward per executed step of the iteration, in [0, 1];
* ``distinct_states``: the distinct states the algorithm made the simulator visit so far, every
  state a simulator transition produced (a planner's expansions, outcome draws, roll-outs and
  executed steps; a learner's env steps) and every start state of a reset, counted by
  :class:`DistinctStates` on the game's threshold-xi cells (:meth:`Scenario.feature_keys`);
  ``new_distinct_states``: of those, first seen in the iteration;
* ``simulator_transitions``: every model or env transition the algorithm caused so far (a
  planner's searches and its executed steps; a learner's env steps);
* ``cpu_seconds``: CPU seconds of the process spent learning so far (``time.process_time``; one
  thread per run in the experiment, so it is the run's compute); ``iteration_time``: wall seconds
  of the iteration;
* ``expanded_states`` (planners only, the paper's "explored states", Figs. 2-4): the distinct
  successors generated when the searches expanded a node, summed over every node of every search
  so far (a state expanded again in a later search counts again); ``new_expanded_states``: those
  of the iteration (the paper's grey tops).

A learner has no ``expanded_states``; a figure or table that puts planners and learners side by
side uses the shared quantities only.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np

#: every algorithm's history keys (and the run CSVs' columns), in this order
SHARED_KEYS = ("iteration", "timesteps", "normalized_reward", "distinct_states", "new_distinct_states",
               "simulator_transitions", "cpu_seconds", "iteration_time")
#: what a planner adds: the paper's count
PLANNER_KEYS = ("expanded_states", "new_expanded_states")

#: metric -> one line of what it counts (docs/metrics.md gives the same, at length)
DEFINITIONS = {
    "timesteps": "executed team steps so far",
    "normalized_reward": "mean team reward per executed step of the iteration, in [0, 1]",
    "distinct_states": "distinct states the algorithm made the simulator visit so far (threshold-xi cells)",
    "new_distinct_states": "distinct states first visited in the iteration",
    "simulator_transitions": "model or env transitions the algorithm caused so far",
    "cpu_seconds": "CPU seconds spent learning so far",
    "iteration_time": "wall seconds of the iteration",
    "expanded_states": "planners: successors of every expanded node, summed over the searches so far (the paper's)",
    "new_expanded_states": "planners: expanded states of the iteration",
}

#: metric -> TensorBoard tag, identical for every algorithm that logs it
TAGS = {
    "normalized_reward": "bench/normalized_reward",
    "distinct_states": "bench/distinct_states",
    "new_distinct_states": "bench/new_distinct_states",
    "simulator_transitions": "bench/simulator_transitions",
    "cpu_seconds": "bench/cpu_seconds",
    "iteration_time": "bench/iteration_time_s",
    "expanded_states": "bench/expanded_states",
    "new_expanded_states": "bench/new_expanded_states",
}
#: the normalized reward with a count as its step: x-axis metric -> tag. TensorBoard steps are
#: integers, so CPU seconds are written as milliseconds
REWARD_CURVES = {
    "simulator_transitions": "bench/reward_vs_simulator_transitions",
    "cpu_seconds": "bench/reward_vs_cpu_ms",
    "expanded_states": "bench/reward_vs_expanded_states",
}


def curve_step(metric: str, value: float) -> int:
    """The TensorBoard step at which a reward curve of :data:`REWARD_CURVES` puts ``value`` of
    ``metric`` (CPU seconds as whole milliseconds, counts as they are)."""
    return int(round(float(value) * 1000 if metric == "cpu_seconds" else float(value)))


class DistinctStates:
    """The distinct states an algorithm made the simulator visit: the game's threshold-xi cells
    (rows of :meth:`Scenario.feature_keys`; equal rows are one state). One counter for planners
    and learners alike."""

    def __init__(self) -> None:
        self._seen: set[bytes] = set()

    def add(self, keys: Iterable[bytes]) -> int:
        """Add state keys (each a key row's bytes); return how many were new."""
        before = len(self._seen)
        self._seen.update(keys)
        return len(self._seen) - before

    def add_key_rows(self, key_rows: np.ndarray) -> int:
        """Add the rows of a ``(B, n_features)`` int64 key array; return how many were new."""
        return self.add(row.tobytes() for row in np.ascontiguousarray(key_rows, dtype=np.int64))

    def add_features(self, game, features: np.ndarray) -> int:
        """Add the states whose team features are ``features`` ``(B, n_features)``."""
        return self.add_key_rows(game.feature_keys(np.asarray(features, dtype=np.float64)))

    def __len__(self) -> int:
        return len(self._seen)

    def __contains__(self, key: bytes) -> bool:
        return key in self._seen

    def key_array(self) -> np.ndarray:
        """The states as a ``(n, key bytes)`` uint8 array, sorted (a game's keys share one width):
        what a model file stores (no pickle)."""
        keys = sorted(self._seen)
        widths = {len(k) for k in keys}
        if len(widths) > 1:
            raise ValueError(f"state keys of different widths {sorted(widths)} cannot be stored as one array")
        width = widths.pop() if widths else 0
        return np.frombuffer(b"".join(keys), dtype=np.uint8).reshape(len(keys), width).copy()

    @classmethod
    def from_key_array(cls, keys: np.ndarray) -> "DistinctStates":
        """The inverse of :meth:`key_array`."""
        keys = np.asarray(keys)
        if keys.dtype != np.uint8 or keys.ndim != 2:
            raise ValueError(f"distinct states must be a 2-d uint8 array of keys, got {keys.dtype} {keys.shape}")
        states = cls()
        states._seen = {row.tobytes() for row in keys}
        return states


__all__ = ["SHARED_KEYS", "PLANNER_KEYS", "DEFINITIONS", "TAGS", "REWARD_CURVES", "curve_step", "DistinctStates"]
