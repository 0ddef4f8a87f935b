"""The metrics every algorithm of the benchmark logs under the same TensorBoard tags, so that one
TensorBoard (and one plot) compares planners and learners on the same axes."""

from __future__ import annotations

from typing import Iterable

import numpy as np
from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat

#: keys of every entry of ``agent.history``, planners' and learners' alike (a planner adds its own
#: after them: ``dataset_size``, ``nodes_expanded``, ...); the run CSVs' columns in this order.
HISTORY_KEYS = ("iteration", "timesteps", "normalized_reward", "explored_states", "new_states",
                "simulator_steps", "iteration_time")

#: metric name -> TensorBoard tag, identical for every algorithm.
TAGS = {
    "normalized_reward": "bench/normalized_reward",
    "explored_states": "bench/explored_states",
    "new_states": "bench/new_states",
    "simulator_steps": "bench/simulator_steps",
    "iteration_time": "bench/iteration_time_s",
}
#: the normalized reward written with the explored-states count as its step (reward vs explored states)
REWARD_VS_EXPLORED_TAG = "bench/reward_vs_explored_states"
#: the normalized reward written with the simulator-steps count as its step
REWARD_VS_SIMULATOR_TAG = "bench/reward_vs_simulator_steps"


class ExploredStates:
    """Distinct states an algorithm made the simulator visit, under the game's threshold-xi
    comparison (rows of :meth:`Scenario.state_keys` that are equal are one state)."""

    def __init__(self) -> None:
        self._seen: set[bytes] = set()

    def add(self, keys: Iterable[bytes]) -> int:
        """Add state keys; return how many were new."""
        before = len(self._seen)
        self._seen.update(keys)
        return len(self._seen) - before

    def add_key_rows(self, key_rows: np.ndarray) -> int:
        return self.add(row.tobytes() for row in np.ascontiguousarray(key_rows))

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
    def from_key_array(cls, keys: np.ndarray) -> "ExploredStates":
        """The inverse of :meth:`key_array`."""
        keys = np.asarray(keys)
        if keys.dtype != np.uint8 or keys.ndim != 2:
            raise ValueError(f"explored states must be a 2-d uint8 array of keys, got {keys.dtype} {keys.shape}")
        explored = cls()
        explored._seen = {row.tobytes() for row in keys}
        return explored


def log_iteration(logger: Logger, metrics: dict, step: int) -> None:
    """Record one iteration's metrics under :data:`TAGS` and the reward-vs-explored-states curve,
    then dump the logger at ``step`` (timesteps)."""
    for name, tag in TAGS.items():
        if name in metrics:
            logger.record(tag, metrics[name])
    for fmt in logger.output_formats:
        if isinstance(fmt, TensorBoardOutputFormat):
            reward = float(metrics["normalized_reward"])
            fmt.writer.add_scalar(REWARD_VS_EXPLORED_TAG, reward, int(metrics["explored_states"]))
            fmt.writer.add_scalar(REWARD_VS_SIMULATOR_TAG, reward, int(metrics["simulator_steps"]))
    logger.dump(step=step)
