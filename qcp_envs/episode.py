"""The episode bookkeeping the env shells share: the current state, its step count, and when the
episode ends (terminated on success, truncated after the game's ``max_cycles`` steps)."""

from __future__ import annotations

import numpy as np

from qcp_envs.checks import check_positive_int
from qcp_envs.core import Scenario, StepResult


def truncated(cycles, terminated, max_cycles: int):
    """Whether episodes that have run ``cycles`` steps and ``terminated`` (or not) are truncated by
    the game's limit: a step that succeeds is a termination, never a truncation. Elementwise."""
    return np.logical_and(np.logical_not(terminated), np.asarray(cycles) >= max_cycles)


class Episode:
    """One running copy of a game (the team env and the PettingZoo env each hold one)."""

    def __init__(self, model: Scenario) -> None:
        self.model = model
        self.max_cycles = model.max_cycles  # the shell's limit; a user may lower it on a made env
        self.state: np.ndarray | None = None  # the raw model state; None before the first reset
        self.cycles = 0
        self.done = False

    def start(self, rng: np.random.Generator) -> np.ndarray:
        self.state = self.model.initial_state(rng)
        self.cycles = 0
        self.done = False
        return self.state

    def check_running(self) -> None:
        """A RuntimeError when there is no episode to step: before the first reset, or ended."""
        if self.state is None:
            raise RuntimeError("step() called before reset(); call reset() to start an episode")
        if self.done:
            raise RuntimeError("step() called after the episode ended; call reset() to start a new one")

    def advance(self, joint: np.ndarray, rng: np.random.Generator) -> tuple[StepResult, bool, bool]:
        """Step with a checked joint action; returns the step's result, terminated, truncated."""
        self.check_running()
        result = self.model.step_batch(self.state[None], joint[None], rng)
        self.state = result.states[0]
        self.cycles += 1
        terminated = bool(result.terminated[0])
        cut = bool(truncated(self.cycles, terminated, self.max_cycles))
        self.done = terminated or cut
        return result, terminated, cut


class EpisodeLimit:
    """The shells' ``max_cycles``: their :class:`Episode`'s limit, which a user may lower on a made env."""

    _episode: Episode

    @property
    def max_cycles(self) -> int:
        """Steps after which an episode is truncated (the game's ``max_cycles``; may be lowered)."""
        return self._episode.max_cycles

    @max_cycles.setter
    def max_cycles(self, value: int) -> None:
        self._episode.max_cycles = check_positive_int("max_cycles", value)
