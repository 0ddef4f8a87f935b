"""The Gymnasium "team" view of a game: one controller picks the joint action and gets the shared
reward. This is what ``gym.make("qcp/...")`` returns and what single-agent libraries train on."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from qcp_envs.checks import check_choice
from qcp_envs.core import Scenario
from qcp_envs.episode import Episode, EpisodeLimit
from qcp_envs.rendering import RENDER_FPS, RENDER_MODES, Renderer


class TeamEnv(EpisodeLimit, gym.Env):
    """A cooperative game as a ``gymnasium.Env``.

    * observation: the team's feature vector (the paper's state features), ``Box`` float32;
    * action: ``MultiDiscrete([n_actions] * n_agents)``, one entry per robot;
    * reward: the shared team reward in [0, 1];
    * terminated on success, truncated after ``max_cycles`` steps (``gym.make(id)`` adds Gymnasium's
      ``TimeLimit`` at the id's ``max_episode_steps``, the game's default ``max_cycles``);
    * ``info``: ``slipped`` (bool per robot), ``executed_action`` (per robot), ``is_success``.

    The pure planning model is ``env.unwrapped.model``.
    """

    metadata = {"render_modes": list(RENDER_MODES), "render_fps": RENDER_FPS}

    def __init__(self, scenario: Scenario, render_mode: str | None = None) -> None:
        self.model = scenario
        self.render_mode = check_choice("render_mode", render_mode, (*RENDER_MODES, None))
        low, high = scenario.feature_bounds
        self.observation_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        self.action_space = spaces.MultiDiscrete(np.full(scenario.n_agents, scenario.n_actions, dtype=np.int64))
        self._episode = Episode(scenario)
        self._renderer = Renderer(scenario, self.render_mode, type(scenario).__name__, RENDER_FPS)

    @property
    def state(self) -> np.ndarray | None:
        """The current raw model state (a copy), e.g. to start a planner's search from it."""
        state = self._episode.state
        return None if state is None else state.copy()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._episode.start(self.np_random)
        if self.render_mode == "human":
            self.render()
        return self._observe(), {}

    def step(self, action):
        self._episode.check_running()
        joint = self.model.check_joint_actions(action)
        result, terminated, truncated = self._episode.advance(joint, self.np_random)
        info = {"slipped": result.slipped[0].copy(), "executed_action": result.executed[0].copy(),
                "is_success": terminated}
        if self.render_mode == "human":
            self.render()
        return self._observe(), float(result.rewards[0]), terminated, truncated, info

    def _observe(self) -> np.ndarray:
        return self.model.features(self._episode.state[None])[0].astype(np.float32)

    def render(self):
        return self._renderer.render(self._episode.state)

    def close(self) -> None:
        self._renderer.close()
        self.model.close()


class FlattenJointAction(gym.ActionWrapper):
    """Turns the ``MultiDiscrete`` joint action into one ``Discrete(n_actions ** n_agents)`` action,
    for algorithms such as DQN that need a single discrete action. Index ``k`` is the joint action
    whose digits in base ``n_actions`` are the robots' actions, robot 0 the most significant."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        if not isinstance(env.action_space, spaces.MultiDiscrete):
            raise ValueError(f"FlattenJointAction needs a MultiDiscrete action space, got {env.action_space}")
        self._nvec = tuple(int(n) for n in env.action_space.nvec)
        self.action_space = spaces.Discrete(int(np.prod(self._nvec)))

    def action(self, action) -> np.ndarray:
        if isinstance(action, np.ndarray) and action.shape == (1,):
            action = action[0]
        if not self.action_space.contains(action):
            raise ValueError(f"joint action index {action!r} is not an integer in [0, {self.action_space.n - 1}]")
        return np.array(np.unravel_index(int(action), self._nvec), dtype=np.int64)

    def joint_to_index(self, joint_action) -> int:
        """The inverse map: a joint action (one entry per robot) to its flat index."""
        return int(np.ravel_multi_index(tuple(int(a) for a in joint_action), self._nvec))
