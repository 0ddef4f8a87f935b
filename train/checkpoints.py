"""What ``python -m train`` attaches to a run: checkpoints that hold exactly the timesteps their
name says, the last committed state kept for Ctrl-C, progress lines for a log file. (Apart from
``train/__main__.py`` so that ``--help`` does not wait for torch and Stable-Baselines3.)"""

from __future__ import annotations

import io
import pathlib
import re
import time

from stable_baselines3.common.callbacks import BaseCallback


def checkpoint_steps(path: pathlib.Path) -> int:
    m = re.search(r"_(\d+)_steps\.zip$", path.name)
    return int(m.group(1)) if m else -1


def save_agent(agent, path: pathlib.Path) -> None:
    """``agent.save`` written atomically (:func:`~eval.files.atomic_write_bytes`): killed at any
    moment, ``path`` is the old file or the new one, never a truncated one."""
    from eval.files import atomic_write_bytes

    buf = io.BytesIO()
    agent.save(buf)
    atomic_write_bytes(path, buf.getvalue())


def team_timesteps(agent) -> int:
    """The agent's timesteps in team steps, the unit of --timesteps (per-robot PPO's SB3 counter
    counts a transition per robot)."""
    return agent.num_timesteps // getattr(agent, "rows_per_team_step", 1)


class _AtCommittedMultiples(BaseCallback):
    """Calls :meth:`_at` whenever the agent's timesteps pass a multiple of ``every``, at a point
    where the agent holds exactly that many: for a planner (an agent that commits its work at
    iteration ends, ``_completed_timesteps``) the end of an iteration, for an SB3 learner any step."""

    def __init__(self, every: int) -> None:
        super().__init__()
        self.every, self.last = every, 0

    def _on_training_start(self) -> None:
        self.last = team_timesteps(self.model)

    def _trains_after_rollout(self) -> bool:
        """An off-policy SB3 learner (DQN) makes its gradient steps after each rollout, outside any
        callback: it holds all of step N's work only when the next rollout starts, or training ends."""
        return hasattr(self.model, "train_freq")

    def _on_step(self) -> bool:
        if not self._trains_after_rollout():
            self._check()
        return True

    def _on_rollout_end(self) -> None:
        if not self._trains_after_rollout():
            self._check()

    def _on_rollout_start(self) -> None:
        if self._trains_after_rollout():
            self._check()

    def _on_training_end(self) -> None:
        self._check()

    def _check(self) -> None:
        n = team_timesteps(self.model)
        if n // self.every > self.last // self.every and n == getattr(self.model, "_completed_timesteps", n):
            self.last = n
            self._at(n)

    def _at(self, timesteps: int) -> None:
        raise NotImplementedError


class Checkpoints(_AtCommittedMultiples):
    """Saves the agent as ``PREFIX_<N>_steps.zip`` (atomically) every ``every`` timesteps, so that a
    checkpoint holds exactly the N timesteps its name says (SB3's ``CheckpointCallback`` saves a
    planner inside an iteration it has not committed)."""

    def __init__(self, every: int, folder: pathlib.Path, prefix: str, keep: int | None = None) -> None:
        super().__init__(every)
        self.folder, self.prefix, self.keep = pathlib.Path(folder), prefix, keep

    def _at(self, timesteps: int) -> None:
        save_agent(self.model, self.folder / f"{self.prefix}_{timesteps}_steps.zip")
        if self.keep:
            prune_checkpoints(self.folder, self.keep)


def prune_checkpoints(folder: pathlib.Path, keep: int) -> list[pathlib.Path]:
    """Delete all but the ``keep`` most advanced checkpoints in ``folder``; returns the deleted ones."""
    found = sorted(pathlib.Path(folder).glob("*_steps.zip"), key=checkpoint_steps, reverse=True)
    for old in found[keep:]:
        old.unlink(missing_ok=True)
    return found[keep:]


class LastCommitted(BaseCallback):
    """Keeps the agent, serialized in memory, as it was at its last committed point (a planner's
    last completed iteration), so that Ctrl-C can save exactly that and nothing half done. SB3
    learners commit at every step: Ctrl-C saves them as they are."""

    def __init__(self) -> None:
        super().__init__()
        self.saved: tuple[int, bytes] | None = None

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        agent = self.model
        if getattr(agent, "_completed_timesteps", None) == agent.num_timesteps:
            buf = io.BytesIO()
            agent.save(buf)
            self.saved = (team_timesteps(agent), buf.getvalue())


class ProgressLines(_AtCommittedMultiples):
    """One line on stdout (flushed) every ``every`` timesteps: what a progress bar shows, for an
    output that is not a terminal (a log file, a pipe, a batch job)."""

    def __init__(self, every: int, total: int, name: str) -> None:
        super().__init__(every)
        self.total, self.name = total, name

    def _on_training_start(self) -> None:
        super()._on_training_start()
        self.first, self.start = team_timesteps(self.model), time.perf_counter()

    def _at(self, timesteps: int) -> None:
        elapsed = time.perf_counter() - self.start
        left = elapsed * (self.total - timesteps) / max(timesteps - self.first, 1)
        history = getattr(self.model, "history", None) or []
        last = (f", {len(history)} iterations, normalized reward {history[-1]['normalized_reward']:.3f}"
                if history else "")
        print(f"{self.name}: {timesteps}/{self.total} timesteps ({100 * timesteps / self.total:.0f}%){last}, "
              f"{elapsed:.1f} s, about {left:.0f} s left", flush=True)
