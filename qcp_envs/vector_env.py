"""The Gymnasium vector env of any game: ``num_envs`` team envs stepped as one batch of the pure model.

``gym.make_vec("qcp/DoorPassing-v1", num_envs=8, vectorization_mode="vector_entry_point")``
returns a :class:`TeamVectorEnv`: the same episodes as ``gymnasium.vector.SyncVectorEnv`` over
``gym.make(id)`` (same seeds, same observations, rewards, terminations, truncations and infos),
but one call of the game's batched ``dynamics`` per step instead of ``num_envs`` env steps.
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from qcp_envs.checks import check_choice, check_enum, check_positive_int
from qcp_envs.core import Scenario
from qcp_envs.episode import truncated as episode_truncated
from qcp_envs.rendering import RENDER_FPS, Renderer

VECTOR_RENDER_MODES = ("rgb_array",)


class TeamVectorEnv(VectorEnv):
    """``num_envs`` copies of a game's team env (:class:`~qcp_envs.team_env.TeamEnv`) as one
    ``gymnasium.vector.VectorEnv`` over the game's batched model.

    * observations ``(num_envs, n_features)`` float32, actions ``(num_envs, n_agents)`` integers
      (``action_space`` is the batched ``MultiDiscrete``), rewards ``(num_envs,)`` float64;
    * an episode terminates on success and is truncated after ``max_cycles`` steps (the game's
      limit, as the team env) or ``max_episode_steps`` (Gymnasium's ``TimeLimit``, which also flags
      a success at that step as truncated), whichever comes first: what ``gym.make(id)`` does.
      ``make_vec`` passes the id's registered ``max_episode_steps`` (the game's default ``max_cycles``);
    * ``autoreset_mode`` (``metadata["autoreset_mode"]``): ``NEXT_STEP`` (the default, as
      ``SyncVectorEnv``), ``SAME_STEP`` (the final observation and info in ``info["final_obs"]`` /
      ``info["final_info"]``, what SB3's VecEnvs do) or ``DISABLED`` (reset ended envs yourself
      with ``reset(options={"reset_mask": ...})``);
    * every copy has its own generator, seeded as ``SyncVectorEnv`` seeds its envs
      (``reset(seed=s)``: copy ``i`` gets ``s + i``) and drawn from exactly as a team env draws, so
      both vector envs give the same episodes;
    * ``info`` holds ``slipped``, ``executed_action`` and ``is_success`` with Gymnasium's ``_key``
      masks; ``states`` are the raw model states of the copies and ``model`` the pure model.
    """

    metadata = {"render_modes": list(VECTOR_RENDER_MODES), "render_fps": RENDER_FPS,
                "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, scenario: Scenario, num_envs: int = 1, *, max_episode_steps: int | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 render_mode: str | None = None) -> None:
        if not isinstance(scenario, Scenario):
            raise ValueError(f"TeamVectorEnv needs a qcp_envs Scenario, got {scenario!r}")
        check_choice("render_mode", render_mode, (*VECTOR_RENDER_MODES, None))
        self.model = scenario
        self.num_envs = check_positive_int("num_envs", num_envs)
        self.autoreset_mode = check_enum("autoreset_mode", autoreset_mode, AutoresetMode)
        self.metadata = dict(self.metadata, autoreset_mode=self.autoreset_mode)
        self.render_mode = render_mode
        self.max_cycles = scenario.max_cycles
        # Gymnasium's TimeLimit (None or -1: none, as in gym.make), on top of the shell's max_cycles
        no_limit = max_episode_steps is None or max_episode_steps == -1
        self.max_episode_steps = None if no_limit else check_positive_int("max_episode_steps", max_episode_steps)
        low, high = scenario.feature_bounds
        self.single_observation_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        self.single_action_space = spaces.MultiDiscrete(np.full(scenario.n_agents, scenario.n_actions, dtype=np.int64))
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._rngs: list[np.random.Generator | None] = [None] * self.num_envs
        self.states: np.ndarray | None = None
        self._cycles = np.zeros(self.num_envs, dtype=np.int64)
        self._ended = np.zeros(self.num_envs, dtype=bool)  # ended at the last step (autoreset pending)
        self._renderer = Renderer(scenario, render_mode, type(scenario).__name__, RENDER_FPS)

    # ------------------------------------------------------------------ reset
    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: dict[str, Any] | None = None):
        """Reset every copy (or those of ``options["reset_mask"]``); ``seed`` as ``SyncVectorEnv``:
        None, an int (copy ``i`` gets ``seed + i``) or one seed per copy."""
        n = self.num_envs
        if seed is None:
            seeds: list = [None] * n
        elif isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
            seeds = [int(seed) + i for i in range(n)]
        else:
            seeds = list(seed)
            if len(seeds) != n:
                raise ValueError(f"seed must be None, an int or a list of num_envs={n} seeds, got {len(seeds)} seeds")
        mask = np.ones(n, dtype=bool)
        if options is not None and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"])
            if mask.shape != (n,) or mask.dtype != np.bool_ or not mask.any():
                raise ValueError(f"options['reset_mask'] must be a bool array of shape ({n},) with at least one True, "
                                 f"got {options['reset_mask']!r}")
            if self.states is None and not mask.all():
                raise RuntimeError("the first reset() must reset every env; reset_mask is for later resets")
        if self.states is None:
            self.states = np.zeros((n, self.model.state_dim))
        for i in np.flatnonzero(mask):
            if seeds[i] is not None or self._rngs[i] is None:
                self._rngs[i] = seeding.np_random(seeds[i])[0]
            self.states[i] = self.model.initial_state(self._rngs[i])
        self._cycles[mask] = 0
        self._ended[mask] = False
        return self._observe(), {}

    # ------------------------------------------------------------------ step
    def step(self, actions):
        """Step every copy with its joint action (``(num_envs, n_agents)`` integers)."""
        if self.states is None:
            raise RuntimeError("step() called before reset(); call reset() to start the episodes")
        actions = self._check_actions(actions)
        n, mode = self.num_envs, self.autoreset_mode
        restart = self._ended if mode is AutoresetMode.NEXT_STEP else np.zeros(n, dtype=bool)
        if mode is AutoresetMode.DISABLED and self._ended.any():
            raise RuntimeError(f"step() on env(s) {np.flatnonzero(self._ended).tolist()} whose episode ended: with "
                               "AutoresetMode.DISABLED reset them with reset(options={'reset_mask': ...})")
        rows = np.flatnonzero(~restart)
        # each copy's slip is drawn from its own generator, exactly as its team env draws it
        executed = actions.copy()
        slipped = np.zeros(actions.shape, dtype=bool)
        for i in rows:
            executed[i : i + 1], slipped[i : i + 1] = self.model.slip(actions[i : i + 1], self._rngs[i])
        rewards = np.zeros(n)
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        if len(rows):
            next_states, r, success = self.model.dynamics(self.states[rows], executed[rows])
            self.states[rows] = next_states
            self._cycles[rows] += 1
            rewards[rows], terminated[rows] = r, success
            truncated[rows] = episode_truncated(self._cycles[rows], success, self.max_cycles)  # the game's limit
            if self.max_episode_steps is not None:  # TimeLimit's: truncates a success at the limit too
                truncated[rows] |= self._cycles[rows] >= self.max_episode_steps
        ended = terminated | truncated
        step_info = {"slipped": slipped, "executed_action": executed, "is_success": terminated.copy()}
        infos: dict[str, Any] = {}
        if mode is AutoresetMode.SAME_STEP and ended.any():
            final_obs = np.full(n, None, dtype=object)
            observed = self._observe()
            for i in np.flatnonzero(ended):
                final_obs[i] = observed[i]
            infos.update(final_obs=final_obs, _final_obs=ended.copy(),
                         final_info=_masked(step_info, ended), _final_info=ended.copy())
            self._restart(ended)
            stepped = ~ended
        else:
            stepped = ~restart
        if restart.any():
            self._restart(restart)
        if stepped.any():
            infos.update(_masked(step_info, stepped))
        self._ended = ended
        return self._observe(), rewards, terminated, truncated, infos

    def _restart(self, rows: np.ndarray) -> None:
        for i in np.flatnonzero(rows):
            self.states[i] = self.model.initial_state(self._rngs[i])
        self._cycles[rows] = 0

    def _observe(self) -> np.ndarray:
        return self.model.features(self.states).astype(np.float32)

    def _check_actions(self, actions) -> np.ndarray:
        n, k = self.num_envs, self.model.n_agents
        a = np.asarray(actions)
        if a.shape == (n, k) and a.dtype.kind in "iu" and a.size and 0 <= a.min() and a.max() < self.model.n_actions:
            return a.astype(np.int64, copy=False)
        if a.ndim != 2 or a.shape[0] != n:
            raise ValueError(f"actions must hold one joint action per env, shape (num_envs={n}, n_agents={k}), "
                             f"got {actions!r}")
        checked = np.empty((n, k), dtype=np.int64)
        for i in range(n):
            try:
                checked[i] = self.model.check_joint_actions(a[i])
            except ValueError as exc:
                raise ValueError(f"env {i}: {exc}") from None
        return checked

    # ------------------------------------------------------------------ the rest
    def render(self) -> tuple[np.ndarray, ...] | None:
        """One RGB frame per copy (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            return self._renderer.render(None)  # warns, as the team env does
        if self.states is None:
            raise RuntimeError("render() called before reset()")
        return tuple(self._renderer.render(s) for s in self.states)

    def close_extras(self, **kwargs: Any) -> None:
        self.model.close()


def _masked(info: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    """Gymnasium's vector info layout: each value for the envs of ``mask`` (zeros elsewhere) and
    its ``_key`` mask."""
    out: dict[str, np.ndarray] = {}
    for key, value in info.items():
        out[key] = np.where(mask.reshape(-1, *([1] * (value.ndim - 1))), value, np.zeros_like(value))
        out[f"_{key}"] = mask.copy()
    return out


def vector_constructor(scenario_cls: type[Scenario], **defaults: Any) -> Callable[..., TeamVectorEnv]:
    """The ``vector_env`` function of a game module (its Gymnasium ``vector_entry_point``):
    ``vector_env(num_envs=1, *, max_episode_steps=None, autoreset_mode=NEXT_STEP,
    render_mode=None, **kwargs)``, every other keyword going to the scenario, as for ``team_env``."""

    def vector_env(num_envs: int = 1, *, max_episode_steps: int | None = None,
                   autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP, render_mode: str | None = None,
                   **kwargs: Any) -> TeamVectorEnv:
        return TeamVectorEnv(scenario_cls(**{**defaults, **kwargs}), num_envs, max_episode_steps=max_episode_steps,
                             autoreset_mode=autoreset_mode, render_mode=render_mode)

    vector_env.__doc__ = (f"{scenario_cls.__name__} as a Gymnasium VectorEnv of ``num_envs`` team envs; other "
                          f"keyword arguments go to :class:`{scenario_cls.__name__}`.")
    return vector_env


__all__ = ["TeamVectorEnv", "vector_constructor"]
