"""The one PettingZoo shell over any :class:`~qcp_envs.core.Scenario` (parallel API; AEC by
PettingZoo's own ``parallel_to_aec`` conversion, which checks each agent's action as it is given)."""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
from gymnasium import spaces
from gymnasium.utils import EzPickle
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from qcp_envs.checks import check_choice
from qcp_envs.core import Scenario
from qcp_envs.episode import Episode, EpisodeLimit
from qcp_envs.rendering import RENDER_FPS, RENDER_MODES, Renderer


class CooperativeParallelEnv(EpisodeLimit, ParallelEnv, EzPickle):
    """A fully cooperative game as a PettingZoo ``ParallelEnv``.

    Every agent observes the team's features plus a one-hot of its own index, and receives the
    same team reward. ``infos[agent]`` holds ``slipped`` (the action was replaced by a random one)
    and ``executed_action``. The episode terminates for all agents on success and is truncated
    after ``max_cycles`` steps. The pure planning model is ``env.model``.
    """

    metadata = {"render_modes": list(RENDER_MODES), "is_parallelizable": True, "render_fps": RENDER_FPS}

    def __init__(self, scenario: Scenario, render_mode: str | None = None, name: str | None = None) -> None:
        EzPickle.__init__(self, scenario, render_mode, name)
        self.model = scenario
        self.render_mode = check_choice("render_mode", render_mode, (*RENDER_MODES, None))
        self.metadata = dict(self.metadata, name=name or scenario.name)
        self.possible_agents = list(scenario.agent_names)
        self.agents: list[str] = []
        low, high = scenario.observation_bounds
        self.observation_spaces = {a: spaces.Box(low, high, dtype=np.float32) for a in self.possible_agents}
        self.action_spaces = {a: spaces.Discrete(scenario.n_actions) for a in self.possible_agents}
        f_low, f_high = scenario.feature_bounds
        self.state_space = spaces.Box(f_low.astype(np.float32), f_high.astype(np.float32), dtype=np.float32)
        self._rng = np.random.default_rng()
        self._episode = Episode(scenario)
        self._renderer = Renderer(scenario, self.render_mode, self.metadata["name"], RENDER_FPS)

    # spaces are built once so that repeated calls return the same object (PettingZoo checks identity)
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[self._check_agent(agent)]

    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[self._check_agent(agent)]

    def _check_agent(self, agent: str) -> str:
        if agent not in self.observation_spaces:
            raise ValueError(f"unknown agent {agent!r}; the agents are {self.possible_agents}")
        return agent

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        state = self._episode.start(self._rng)
        self.agents = self.possible_agents[:]
        obs = self.model.observations(state[None])[0]
        if self.render_mode == "human":
            self.render()
        return {a: obs[i] for i, a in enumerate(self.agents)}, {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]):
        self._episode.check_running()
        joint = self.model.check_action_dict(actions, self.agents)
        result, terminated, truncated = self._episode.advance(joint, self._rng)
        reward = float(result.rewards[0])
        obs = self.model.observations(result.states)[0]
        agents = self.agents
        observations = {a: obs[i] for i, a in enumerate(agents)}
        rewards = dict.fromkeys(agents, reward)
        terminations = dict.fromkeys(agents, terminated)
        truncations = dict.fromkeys(agents, truncated)
        slipped, executed = result.slipped[0].tolist(), result.executed[0].tolist()
        infos = {a: {"slipped": slipped[i], "executed_action": executed[i]} for i, a in enumerate(agents)}
        if terminated or truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        """The global state: the team's feature vector (float32)."""
        if self._episode.state is None:
            raise RuntimeError("state() called before reset()")
        return self.model.features(self._episode.state[None])[0].astype(np.float32)

    def render(self):
        return self._renderer.render(self._episode.state)

    def close(self) -> None:
        self._renderer.close()
        self.model.close()


class CheckedAECWrapper(parallel_to_aec_wrapper):
    """PettingZoo's ``parallel_to_aec_wrapper`` that checks each agent's action when that agent
    steps: an invalid one (NaN, out of range, a wrong type) is a ValueError naming the agent and
    the allowed actions, and is not kept, so the agent whose turn it is still has it and the next
    agent's valid step is never blamed for it. (The plain wrapper keeps any action and checks them
    all when the last agent steps.)"""

    def step(self, action):
        agent = self.agent_selection
        if not (self.terminations.get(agent) or self.truncations.get(agent)):  # a done agent's None: PettingZoo's
            action = self.env.model.check_action(agent, action)  # raises before anything is kept
        super().step(action)


def game_constructors(scenario_cls: type[Scenario], name: str, **defaults) -> tuple[Callable, ...]:
    """The module functions ``(env, raw_env, parallel_env, team_env)`` of one game: the PettingZoo
    AEC env, the unwrapped AEC env, the PettingZoo parallel env and the Gymnasium team env.

    Every keyword except ``render_mode`` goes to the scenario (``max_cycles``, ``slip_prob`` and the
    game's own parameters), so ``parallel_env(n_agents=4, grid_size=5)`` needs no code change.
    """

    def parallel_env(render_mode: str | None = None, **kwargs) -> CooperativeParallelEnv:
        return CooperativeParallelEnv(scenario_cls(**{**defaults, **kwargs}), render_mode=render_mode, name=name)

    def raw_env(render_mode: str | None = None, **kwargs):
        return CheckedAECWrapper(parallel_env(render_mode=render_mode, **kwargs))

    def env(render_mode: str | None = None, **kwargs):  # what pettingzoo's parallel_to_aec builds, checked
        return OrderEnforcingWrapper(CheckedAECWrapper(parallel_env(render_mode=render_mode, **kwargs)))

    def team_env(render_mode: str | None = None, **kwargs):
        from qcp_envs.team_env import TeamEnv

        return TeamEnv(scenario_cls(**{**defaults, **kwargs}), render_mode=render_mode)

    for fn, what in ((parallel_env, "PettingZoo ParallelEnv"), (raw_env, "unwrapped AEC env"), (env, "AEC env"),
                     (team_env, "Gymnasium team env (joint MultiDiscrete action, shared reward)")):
        fn.__doc__ = f"{name} as a {what}; keyword arguments go to :class:`{scenario_cls.__name__}`."
        fn.__qualname__ = fn.__name__
    return env, raw_env, parallel_env, team_env
