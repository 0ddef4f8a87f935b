"""The metrics callback of the SB3 learners: the benchmark's shared TensorBoard tags and history,
written every ``log_every`` team steps (:class:`BenchMetricsCallback`)."""

from __future__ import annotations

import time

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat

from qcp_agents.metrics import log_iteration
from qcp_envs.checks import check_positive_int

#: team steps per logged "iteration" of a learner (see :class:`BenchMetricsCallback`).
DEFAULT_LOG_EVERY = 500


class BenchMetricsCallback(BaseCallback):
    """Writes the benchmark's shared metrics for an SB3 learner (attached by ``learn``).

    One *iteration* of a learner is a window of ``log_every`` team steps (env steps of the game,
    summed over the parallel envs; checked after every vector step, so a window closes at the first
    vector step that reaches it, and the last, possibly shorter, window is closed when ``learn``
    ends). At the end of each window the callback

    * computes the shared metrics of :mod:`qcp_envs.metrics` (the same meaning as a planner's):
      ``normalized_reward``, the mean team reward per team step over the window (the reward the
      behaviour policy, exploration included, collected: in [0, 1] like the planners'),
      ``distinct_states`` (distinct states the learner made the simulator visit over the agent's
      whole life, counted by :class:`~qcp_envs.metrics.DistinctStates`), ``new_distinct_states``
      (of those, first seen in this window), ``simulator_transitions`` (team steps over the
      agent's life: a learner only steps the simulator by acting), ``cpu_seconds`` (CPU seconds
      of the process over the agent's ``learn`` calls, training updates included) and
      ``iteration_time`` (wall-clock seconds of the window);
    * writes them with :func:`qcp_agents.metrics.log_iteration` (the tags of
      :data:`~qcp_envs.metrics.TAGS` and the reward curves) at step ``timesteps`` (team steps of
      this ``learn``'s count), through a logger of its own that shares the agent's TensorBoard
      writer, so SB3's own ``rollout/`` and ``train/`` values are not flushed at the wrong step;
    * appends the dict to ``agent.history``.

    A state is a row of :meth:`Scenario.feature_keys` of an observation's feature part (the team
    env's observation *is* the feature vector, the per-robot observation is the features plus a
    one-hot), i.e. the game's threshold-xi cell, as the planners count the nodes of their trees.
    The first observation of every episode and the terminal one (from ``terminal_observation``) are
    counted as well.
    """

    def __init__(self, log_every: int = DEFAULT_LOG_EVERY, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.log_every = check_positive_int("log_every", log_every)

    # the agent (self.model) holds the state that outlives one learn(): history, distinct states, counters
    def _on_training_start(self) -> None:
        agent = self.model
        self.game = agent.game
        if self.game is None:
            raise ValueError("the agent's env has no qcp game model; cannot count distinct states")
        self.rows_per_team = int(agent.rows_per_team_step)
        self.n_features = self.game.n_features
        formats = [f for f in self.model.logger.output_formats if isinstance(f, TensorBoardOutputFormat)]
        self.bench_logger = Logger(folder=None, output_formats=formats)
        self._start_window()
        last = getattr(agent, "_last_obs", None)
        if last is not None:
            self._window_new += agent.distinct.add_key_rows(self._keys(np.asarray(last)))

    def _start_window(self) -> None:
        self._window_start = time.perf_counter()
        self._window_cpu = time.process_time()
        self._window_steps = 0
        self._window_reward = 0.0
        self._window_new = 0

    def _keys(self, obs: np.ndarray) -> np.ndarray:
        rows = obs.reshape(-1, obs.shape[-1])[:: self.rows_per_team, : self.n_features]
        return self.game.feature_keys(rows.astype(np.float64))

    def _on_step(self) -> bool:
        rewards = np.asarray(self.locals["rewards"], dtype=np.float64)
        new_obs = np.asarray(self.locals["new_obs"])
        dones = np.asarray(self.locals["dones"], dtype=bool)
        infos = self.locals.get("infos", ())
        if len(infos) == len(rewards) and all("team_reward" in info for info in infos):
            rewards = np.array([info["team_reward"] for info in infos])  # the env's, not the learner's
        agent = self.model
        team_steps = len(rewards) // self.rows_per_team
        self._window_steps += team_steps
        self._window_reward += float(rewards.sum()) / self.rows_per_team
        agent.simulator_transitions += team_steps
        keys = [self._keys(new_obs)]
        for i in np.flatnonzero(dones)[:: self.rows_per_team]:
            terminal = infos[i].get("terminal_observation") if i < len(infos) else None
            if terminal is not None:
                keys.append(self._keys(np.asarray(terminal)[None]))
        self._window_new += agent.distinct.add_key_rows(np.concatenate(keys))
        if self._window_steps >= self.log_every:
            self._close_window()
        return True

    def _close_window(self) -> None:
        if self._window_steps == 0:
            return
        agent = self.model
        agent.iteration += 1
        agent.cpu_seconds += time.process_time() - self._window_cpu
        entry = {
            "iteration": agent.iteration,
            "timesteps": int(agent.num_timesteps // self.rows_per_team),
            "normalized_reward": self._window_reward / self._window_steps,
            "distinct_states": len(agent.distinct),
            "new_distinct_states": self._window_new,
            "simulator_transitions": int(agent.simulator_transitions),
            "cpu_seconds": agent.cpu_seconds,
            "iteration_time": time.perf_counter() - self._window_start,
        }
        agent.history.append(entry)
        log_iteration(self.bench_logger, {**entry, "iterations": entry["iteration"]}, entry["timesteps"])
        if self.verbose >= 1:
            print(f"iteration {entry['iteration']}: reward {entry['normalized_reward']:.3f}, distinct states "
                  f"{entry['distinct_states']} (+{entry['new_distinct_states']}), {entry['iteration_time']:.2f}s")
        self._start_window()

    def _on_training_end(self) -> None:
        self._close_window()



__all__ = ["BenchMetricsCallback", "DEFAULT_LOG_EVERY"]
