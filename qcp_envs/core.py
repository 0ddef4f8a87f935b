"""The planning model every game implements: a pure, batched, seedable simulator.

A :class:`Scenario` is the whole game. It holds no episode state: a game state is a float64
vector of length ``state_dim`` and every method maps arrays of states to arrays, so a planner can
branch from any state, run many roll-outs as one batch and never restore a simulator.

Protocol (what a new game implements)::

    sample_initial_states(rng, n) -> (n, state_dim)
    dynamics(states, actions)     -> (next_states, rewards, success)   # deterministic, batched
    features(states)              -> (B, n_features)                   # the paper's state features
    render(state, width, height)  -> (height, width, 3) uint8         # the shells pass render_size

Everything else (the 5% slip, single-state stepping, per-agent observations, state keys for the
explored-states count, input validation) is generic and lives here.
"""

from __future__ import annotations

import abc
import functools
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from qcp_envs.checks import check_positive_int, check_probability

DEFAULT_SLIP_PROB = 0.05


@dataclass(frozen=True)
class StepResult:
    """Outcome of stepping a batch of ``B`` states with a batch of joint actions.

    ``executed`` are the actions the robots really performed (after slips), ``slipped`` marks the
    agents whose action was replaced by a uniformly drawn one.
    """

    states: np.ndarray  # (B, state_dim) float64
    rewards: np.ndarray  # (B,) float64 in [0, 1], shared by the whole team
    terminated: np.ndarray  # (B,) bool: the task was achieved
    slipped: np.ndarray  # (B, n_agents) bool
    executed: np.ndarray  # (B, n_agents) int64


@dataclass(frozen=True)
class GameVersion:
    """One version of a game's id, for its card's version history (:attr:`Scenario.version_history`,
    oldest first; the last is the registered id's ``-vN``).

    ``version`` is the ``N`` of ``-vN``, ``release`` the qcp-bench release that shipped it (such as
    ``"0.2.0"``), ``change`` one line: what changed from the previous version, and why."""

    version: int
    release: str
    change: str


class Scenario(abc.ABC):
    """A cooperative stochastic game with a shared reward (see the module docstring).

    :param slip_prob: probability that an agent's action is replaced by a uniformly drawn action
        (the paper's 5% stochastic action outcomes).
    :param max_cycles: episode length after which the shells truncate.
    """

    #: Short identifier, e.g. ``"coop_nav"``.
    name: str = "scenario"
    #: Names of the per-agent actions, in index order.
    action_names: tuple[str, ...] = ()
    #: Default episode length (the Gymnasium id's ``max_episode_steps``).
    default_max_cycles: int = 100
    #: ``(width, height)`` of the frames the env shells ask :meth:`render` for.
    render_size: tuple[int, int] = (400, 400)
    #: The action that leaves a robot where it is (``noop``), or None when the game has none.
    idle_action: int | None = None
    #: True when :meth:`features` returns the state itself, so the model can step from features.
    features_are_state: bool = False

    # What the game's card says (qcp_envs.cards); every field is optional: an empty one reads
    # "not stated" there, and qcp_envs.testing.check_game checks only that what is stated agrees.
    #: action name -> what it does, e.g. ``{"up": "one cell up (+y); blocked by walls and edges"}``
    action_meanings: Mapping[str, str] = {}
    #: the unit of each feature, in :attr:`feature_names` order (``"cells"``, ``"m"``); () = not stated
    feature_units: tuple[str, ...] = ()
    #: the reward in one line
    reward_summary: str = ""
    #: when an episode succeeds, in one line
    success_summary: str = ""
    #: the id's versions, oldest first (:class:`GameVersion`)
    version_history: tuple[GameVersion, ...] = ()

    def __init__(self, *, slip_prob: float = DEFAULT_SLIP_PROB, max_cycles: int | None = None) -> None:
        self.slip_prob = check_probability("slip_prob", slip_prob)
        self.max_cycles = check_positive_int(
            "max_cycles", self.default_max_cycles if max_cycles is None else max_cycles
        )

    # ------------------------------------------------------------------ described by subclasses
    @property
    @abc.abstractmethod
    def agent_names(self) -> tuple[str, ...]:
        """Names of the agents, in index order."""

    @property
    @abc.abstractmethod
    def feature_names(self) -> tuple[str, ...]:
        """Names of the paper's state features, in order."""

    @property
    @abc.abstractmethod
    def state_dim(self) -> int:
        """Length of the raw state vector."""

    @property
    @abc.abstractmethod
    def feature_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of each feature (for observation spaces)."""

    @property
    @abc.abstractmethod
    def state_resolution(self) -> np.ndarray:
        """Per-feature threshold xi: two states closer than this in every feature are the same state
        for the explored-states count and for tree search (the paper's comparison operator)."""

    @abc.abstractmethod
    def sample_initial_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` states drawn from the initial distribution Delta, shape ``(n, state_dim)``."""

    @abc.abstractmethod
    def dynamics(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Deterministic batched transition for already-executed actions.

        :param states: ``(B, state_dim)``; never modified.
        :param actions: ``(B, n_agents)`` int64, each in ``[0, n_actions)``.
        :return: ``(next_states, rewards, success)`` with shapes ``(B, state_dim)``, ``(B,)`` in
            [0, 1] and ``(B,)`` bool.
        """

    @abc.abstractmethod
    def features(self, states: np.ndarray) -> np.ndarray:
        """The paper's feature vectors of a batch of states, shape ``(B, n_features)`` float64."""

    @abc.abstractmethod
    def render(self, state: np.ndarray, width: int = 400, height: int = 400) -> np.ndarray:
        """An RGB picture of one state, ``(height, width, 3)`` uint8."""

    def close(self) -> None:
        """Release external resources (physics clients). Pure-numpy games have none."""

    # ------------------------------------------------------------------ what a Q-function sees
    def agent_view(self, features: np.ndarray, agent: int) -> np.ndarray:
        """What agent ``agent``'s action-value function sees of team feature vectors ``(B, F)``:
        an array ``(B, D)``. Default: the team features themselves (the paper's state); a game may
        give each agent its own view (e.g. its offset to its target), which the planners' learned
        values generalise over far better (docs/q_functions.md)."""
        return features

    def compiled_kernel(self):
        """The game's compiled model for compiled searches, a :class:`qcp_envs.kernels.GameKernel`
        (its dynamics, features and agent views as numba functions, with this game's constants),
        or None (the default): the game then runs the Python search, with the same results at a
        fraction of the speed. A kernel must compute exactly what :meth:`dynamics`,
        :meth:`features` and :meth:`agent_view` compute (``qcp_envs.testing.check_game`` compares
        them)."""
        return None

    @property
    def has_afterstates(self) -> bool:
        """Whether :meth:`afterstate_features` works: the features are the state and a robot can idle."""
        return self.features_are_state and self.idle_action is not None

    def afterstate_features(self, features: np.ndarray, joint_actions: np.ndarray) -> np.ndarray:
        """Features after the deterministic transition (no slip) of ``joint_actions`` ``(B, n_agents)``
        from the states whose features are ``features`` ``(B, F)``: the *afterstates* through which
        Q-functions can see an action by the state it leads to."""
        if not self.has_afterstates:
            raise NotImplementedError(f"{type(self).__name__} has no afterstates: its features are not its "
                                      "state or it has no idle action")
        return self.features(self.dynamics(features, joint_actions)[0])

    # ------------------------------------------------------------------ generic
    def agent_action_names(self, agent: str) -> tuple[str, ...]:
        """The names of agent ``agent``'s actions, in index order (``n_actions`` of them: the joint
        action space is shared); default :attr:`action_names` for every agent. A game whose agents
        read the same indices differently (a robot and a crane) overrides it."""
        return self.action_names

    @property
    def n_agents(self) -> int:
        return len(self.agent_names)

    @property
    def n_actions(self) -> int:
        return len(self.action_names)

    @property
    def n_features(self) -> int:
        return len(self.feature_names)

    @property
    def observation_dim(self) -> int:
        """Length of one agent's observation: the team features plus a one-hot agent index."""
        return self.n_features + self.n_agents

    def initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """One state drawn from the initial distribution, shape ``(state_dim,)``."""
        return self.sample_initial_states(rng, 1)[0]

    def slip(self, actions: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Apply the stochastic action outcome: each agent's action is replaced with probability
        ``slip_prob`` by one drawn uniformly from all actions (possibly the same one)."""
        slipped = rng.random(actions.shape) < self.slip_prob
        if not slipped.any():
            return actions, slipped
        random_actions = rng.integers(0, self.n_actions, size=actions.shape)
        return np.where(slipped, random_actions, actions), slipped

    def step_batch(self, states: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> StepResult:
        """Step ``B`` states with ``B`` joint actions: slip, then :meth:`dynamics`.

        Consumes ``rng`` and nothing else; ``states`` and ``actions`` are not modified.
        Inputs are trusted (planners call this in their inner loop): use
        :meth:`check_joint_actions` on anything a user gave.
        """
        executed, slipped = self.slip(np.asarray(actions, dtype=np.int64), rng)
        next_states, rewards, success = self.dynamics(states, executed)
        return StepResult(next_states, rewards, success, slipped, executed)

    def step(self, state: np.ndarray, joint_action: Sequence[int] | np.ndarray, rng: np.random.Generator) -> StepResult:
        """Step one state (``(state_dim,)``) with one joint action (``(n_agents,)``).

        Exactly :meth:`step_batch` on a batch of one, so both consume ``rng`` identically. The
        joint action is validated; the result holds arrays with a leading batch axis of 1.
        """
        actions = self.check_joint_actions(joint_action)
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (self.state_dim,) or not np.isfinite(state).all():
            raise ValueError(f"state must be a finite raw state of shape ({self.state_dim},), got shape {state.shape}"
                             + ("" if state.shape != (self.state_dim,) else " with a NaN or infinite value"))
        return self.step_batch(state[None], actions[None], rng)

    def observations(self, states: np.ndarray) -> np.ndarray:
        """Per-agent observations ``(B, n_agents, observation_dim)`` float32: every agent sees the
        team features (the game is fully observable) followed by a one-hot of its own index, so
        that one network can serve all agents (parameter sharing)."""
        feats = self.features(states)
        obs = np.repeat(self._one_hot_observation[None], feats.shape[0], axis=0)
        obs[:, :, : self.n_features] = feats[:, None, :]
        return obs

    @functools.cached_property
    def _one_hot_observation(self) -> np.ndarray:
        template = np.zeros((self.n_agents, self.observation_dim), dtype=np.float32)
        template[np.arange(self.n_agents), self.n_features + np.arange(self.n_agents)] = 1.0
        return template

    @property
    def observation_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        low, high = self.feature_bounds
        low = np.concatenate([low, np.zeros(self.n_agents)]).astype(np.float32)
        high = np.concatenate([high, np.ones(self.n_agents)]).astype(np.float32)
        return low, high

    def state_keys(self, states: np.ndarray) -> np.ndarray:
        """Integer cell of each state on the grid of size :attr:`state_resolution`,
        ``(B, n_features)`` int64. Equal rows are the same state for counting and for search."""
        return self.feature_keys(self.features(states))

    def feature_keys(self, features: np.ndarray) -> np.ndarray:
        """:meth:`state_keys` for feature vectors already computed."""
        return np.floor(features / self.state_resolution + 0.5).astype(np.int64)

    # ------------------------------------------------------------------ validation
    def check_joint_actions(self, joint_action: Any) -> np.ndarray:
        """Validate a user's joint action (sequence of ``n_agents`` integers) and return it as int64.

        :raises ValueError: naming the agent, the value and what is allowed.
        """
        if isinstance(joint_action, Mapping):
            return self.check_action_dict(joint_action, self.agent_names)
        try:
            values = list(np.asarray(joint_action, dtype=object).reshape(-1))
        except Exception as exc:  # pragma: no cover - np.asarray(object) rarely fails
            raise ValueError(f"joint action {joint_action!r} is not a sequence of {self.n_agents} integers") from exc
        if np.ndim(joint_action) > 1 or len(values) != self.n_agents:
            raise ValueError(
                f"joint action {joint_action!r} must hold exactly one action per agent "
                f"({self.n_agents}: {', '.join(self.agent_names)})"
            )
        return np.array(
            [self.check_action(agent, value) for agent, value in zip(self.agent_names, values)], dtype=np.int64
        )

    def check_action_dict(self, actions: Mapping[str, Any], expected_agents: Sequence[str]) -> np.ndarray:
        """Validate a PettingZoo action dict that must have an action for each of ``expected_agents``."""
        if not isinstance(actions, Mapping):
            raise ValueError(f"actions must be a dict mapping agent name to action, got {type(actions).__name__}")
        if len(actions) == len(self.agent_names) == len(expected_agents):  # the common case: everyone acts
            try:
                values = [actions[a] for a in self.agent_names]
            except KeyError:
                pass
            else:
                return np.array([self.check_action(a, v) for a, v in zip(self.agent_names, values)], dtype=np.int64)
        unknown = [a for a in actions if a not in self.agent_names]
        if unknown:
            raise ValueError(f"unknown agent {unknown[0]!r} in actions; the agents are {list(self.agent_names)}")
        missing = [a for a in expected_agents if a not in actions]
        if missing:
            raise ValueError(f"no action for agent {missing[0]!r}; every live agent needs one: {list(expected_agents)}")
        return np.array([self.check_action(a, actions[a]) for a in self.agent_names], dtype=np.int64)

    def check_action(self, agent: str, value: Any) -> int:
        """One agent's action as an int in ``[0, n_actions)``, or a ValueError that says why not."""
        if type(value) is int or type(value) is np.int64:  # the common case, checked first for speed
            if 0 <= value < self.n_actions:
                return int(value)
        allowed = f"an integer in [0, {self.n_actions - 1}] ({', '.join(self.action_names)})"
        if isinstance(value, np.ndarray) and value.shape == ():
            value = value.item()
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer, float, np.floating)):
            raise ValueError(f"action {value!r} of agent {agent!r} has type {type(value).__name__}; expected {allowed}")
        if isinstance(value, (float, np.floating)):
            if not np.isfinite(value) or value != int(value):
                raise ValueError(f"action {value!r} of agent {agent!r} is not a whole number; expected {allowed}")
        if not 0 <= value < self.n_actions:
            raise ValueError(f"action {value!r} of agent {agent!r} is out of range; expected {allowed}")
        return int(value)


