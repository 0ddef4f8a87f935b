"""Writing the benchmark's metrics (:mod:`qcp_envs.metrics`, one meaning per name for every
algorithm) to TensorBoard through an SB3 logger, planners and learners alike."""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat

from qcp_envs.metrics import REWARD_CURVES, TAGS, curve_step


def log_iteration(logger: Logger, metrics: dict, step: int) -> None:
    """Record one iteration's metrics under :data:`~qcp_envs.metrics.TAGS` (those it has: a
    learner has no expanded states) and the reward curves of :data:`~qcp_envs.metrics.REWARD_CURVES`
    (the normalized reward with the count as its step), then dump the logger at ``step`` (timesteps)."""
    for name, tag in TAGS.items():
        if name in metrics:
            logger.record(tag, metrics[name])
    for fmt in logger.output_formats:
        if isinstance(fmt, TensorBoardOutputFormat):
            reward = float(metrics["normalized_reward"])
            for name, tag in REWARD_CURVES.items():
                if name in metrics and np.isfinite(metrics[name]):
                    fmt.writer.add_scalar(tag, reward, curve_step(name, metrics[name]))
    logger.dump(step=step)


__all__ = ["log_iteration"]
