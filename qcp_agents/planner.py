"""The iterative planner of Alg. 1 with the Stable-Baselines3 agent surface.

:class:`UCTPlanner` is the loop every UCT-based algorithm of the benchmark shares; an algorithm is
the loop plus an :class:`~qcp_agents.expansion.ExpansionRule` (:class:`~qcp_agents.qcp.QCP` plugs in
Q-CP's admissible actions; the baselines plug in theirs). One iteration ``i``:

1. ``s_0 ~ Delta``: the environment is reset (seeded from the run's seed and ``i``);
2. for ``t = 0 .. T-1``: at the current state every agent ``j`` runs its UCT search, guided by
   ``Q-hat^{i-1}`` (its tried edges become samples); the team then executes the searches'
   recommended joint action for one step — a "timestep" of ``learn``;
3. every sampled edge becomes a sample ``(s, a_j, Q^i_j(s, a_j))`` of agent ``j``'s aggregated
   dataset ``D_j^{0:i}``, with the Q-learning target of Eq. 1;
4. ``Q-hat_j`` is refit on all of ``D_j^{0:i}`` (after every step by default, ``learning.refit``),
   every target recomputed with the current ``Q-hat``; ``pi_j = argmax_a Q-hat_j(s, a)``.

Every iteration draws from its own seeded generator, so resuming from a checkpoint taken at an
iteration's end (``train``'s) reproduces an uninterrupted run exactly. With
``learning={"refit": "iteration"}`` the agent also changes only when an iteration completes, so a
``learn`` interrupted in-process loses at most the iteration in progress; with the default
``"step"`` it keeps the steps done (their samples and refits).
"""

from __future__ import annotations

import dataclasses
import io
import math
import pathlib
import time
from typing import Any, ClassVar, TypeVar

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.utils import get_device
from stable_baselines3.common.vec_env import VecEnv

from qcp_agents.config import LearningConfig, RolloutConfig
from qcp_agents.dataset import AggregatedDataset, InputCodes, q_learning_targets
from qcp_agents.expansion import ExpansionRule
from qcp_agents.metrics import log_iteration
from qcp_agents.migration import KEYWORD_MOVES, REMOVED_KEYWORDS, moved_keywords_message, upgrade_keywords
from qcp_agents.policies import AgentQFunction, GMMPolicy, MlpPolicy, QPolicy
from qcp_agents.serialization import ModelFileError, decode, encode, excerpt, read_model_file, write_model_file
from qcp_agents.compiled_search import CompiledUCTSearch
from qcp_agents.uct import Edge, SearchConfig
from qcp_envs.core import Scenario
from qcp_envs.checks import check_positive_int, check_probability, check_seed
from qcp_envs.metrics import DistinctStates
from qcp_envs.registration import check_file_env_id, make_team_env
from qcp_envs.versions import check_saved_fingerprint, model_digest

SelfPlanner = TypeVar("SelfPlanner", bound="UCTPlanner")

#: the largest counter (timesteps, iterations ...) a saved file may hold: counts are int64 arrays
MAX_SAVED_COUNTER = 2**62

#: the model file format: 4 is data only (qcp_agents.serialization) with the settings of issue 25
#: and the metrics of issue 36 (qcp_envs.metrics); 3 (the earlier metrics' names) loads with its
#: history renamed (:func:`_upgrade_metrics`); 2 (the same data, the earlier keywords) loads with
#: the behaviour it was saved with or is refused when it used a removed knob; 1, SB3's pickling
#: zip, is refused
FORMAT_TAG = "qcp-bench/uct-planner/4"
FORMAT_V3 = "qcp-bench/uct-planner/3"
FORMAT_V2 = "qcp-bench/uct-planner/2"
#: the history keys of formats 2 and 3 that issue 36 renamed (their counts are the same)
_RENAMED_METRICS = {"explored_states": "expanded_states", "new_states": "new_expanded_states",
                    "simulator_steps": "simulator_transitions"}


def _naming(exc: ModelFileError, name) -> ModelFileError:
    """``exc`` if its message names the file ``name``, else the same message prefixed with it."""
    return exc if str(name) in str(exc) else ModelFileError(f"cannot load {name!r}: {exc}")


def _upgrade_metrics(attributes: dict[str, Any]) -> dict[str, Any]:
    """A format-2 or -3 planner's counters and history under today's metric names. What those
    versions did not count is NaN: CPU seconds, and the distinct states (their ``distinct_states``
    counted the expanded successors alone; the file's set of those keys is where today's count
    goes on from)."""
    attributes = dict(attributes)
    if "simulator_steps" in attributes:
        attributes["simulator_transitions"] = attributes.pop("simulator_steps")
    attributes["cpu_seconds"] = math.nan
    history = attributes.get("history", [])
    if isinstance(history, list) and all(isinstance(entry, dict) for entry in history):  # else refused on load
        attributes["history"] = [
            {**{_RENAMED_METRICS.get(k, k): v for k, v in entry.items() if k != "distinct_states"},
             "distinct_states": math.nan, "new_distinct_states": math.nan, "cpu_seconds": math.nan}
            for entry in history]
    return attributes


def _planner_keywords(cls: type) -> list[str]:
    """The keywords a planner class takes (its own and its bases' up to UCTPlanner)."""
    import inspect

    return [p for k in cls.__mro__ if issubclass(k, UCTPlanner) and "__init__" in vars(k)
            for p in inspect.signature(k.__init__).parameters
            if p not in ("self", "kwargs", "_init_setup_model", "policy", "env")]


def _subclasses(cls: type) -> list[type]:
    """``cls`` and every class derived from it (the classes a model file may name)."""
    found = [cls]
    for sub in cls.__subclasses__():
        found += _subclasses(sub)
    return found


@dataclasses.dataclass
class _IterationTally:
    """What one iteration's searches and steps add up to, until the iteration is closed."""

    visited_keys: list = dataclasses.field(default_factory=list)  # every state a transition produced
    expanded: int = 0  # the paper's count: each expanded node's distinct successors
    expansions: int = 0
    transitions: int = 0  # simulator transitions: the searches' and the executed ones
    refit_time: float = 0.0
    rewards: list = dataclasses.field(default_factory=list)
    successes: int = 0

    def add(self, result) -> None:
        self.visited_keys.extend(result.expanded_keys if result.visited_keys is None else result.visited_keys)
        self.expanded += result.expanded_states
        self.expansions += result.nodes_expanded
        self.transitions += result.simulator_steps


class UCTPlanner(BaseAlgorithm):
    """An iterative UCT planner that learns action values from its searches (Alg. 1).

    :param policy: the approximator of ``Q-hat``: ``"GMMPolicy"`` (Gaussian Mixture Regression, the
        paper's) or ``"MlpPolicy"`` (a small torch Q-network ensemble), or a :class:`QPolicy` class.
    :param env: a qcp game's Gymnasium team env (``gym.make("qcp/...")``) or its id; the planner
        searches with the game's pure model ``env.unwrapped.model``.
    :param policy_steps: T, the paper's "policy execution timesteps": team steps executed (and
        searched from) per iteration.
    :param horizon: H, the UCT horizon (paper: 4).
    :param n_simulations: simulations (descents) per search; not given by the paper.
    :param n_rollouts: M, roll-outs per expanded successor, run as one batch (paper: 3).
    :param exploration: C of Eq. 8 (paper: 0.7).
    :param alpha: the learning rate of the Q-learning update, Eq. 1 (paper: 0.2).
    :param gamma: discount (paper: 0.8).
    :param epsilon: in roll-outs every agent follows its policy epsilon-greedy (the paper's step 2c).
    :param rollout: :class:`~qcp_agents.config.RolloutConfig` (or a dict of its fields): the
        roll-outs' cap and what a capped one adds.
    :param learning: :class:`~qcp_agents.config.LearningConfig` (or a dict): which edges become
        samples, Eq. 1's target, when ``Q-hat`` is refit, and the ``Q-hat = 0`` ablation.
    :param policy_kwargs: keyword arguments of the approximator (e.g. ``max_components``, or
        ``inputs`` / ``view``, see :mod:`qcp_agents.policies`).
    :param tensorboard_log: folder for TensorBoard logs (None: no TensorBoard); as in SB3 a run is
        named after ``learn``'s ``tb_log_name``, by default the class name (``QCP_1``, ``QCP_2``, ...).
    :param verbose: 0 silent, 1 iteration summaries.
    :param seed: seeds everything (searches, environment resets, approximators).
    :param device: unused by the GMM; kept for the SB3 surface.
    """

    policy_aliases: ClassVar[dict[str, type]] = {"GMMPolicy": GMMPolicy, "MlpPolicy": MlpPolicy}
    #: the settings objects a planner takes, by keyword
    SETTINGS: ClassVar[dict[str, type]] = {"rollout": RolloutConfig, "learning": LearningConfig}
    #: the flat keywords that configure the search (SearchConfig)
    SEARCH_KEYWORDS: ClassVar[tuple[str, ...]] = ("horizon", "n_simulations", "n_rollouts", "exploration", "gamma",
                                                  "epsilon")
    policy: QPolicy

    def __init__(self, policy: str | type[QPolicy], env, *, policy_steps: int = 10, horizon: int = 4,
                 n_simulations: int = 32, n_rollouts: int = 3, exploration: float = 0.7, alpha: float = 0.2,
                 gamma: float = 0.8, epsilon: float = 0.1,
                 rollout: RolloutConfig | dict[str, Any] | None = None,
                 learning: LearningConfig | dict[str, Any] | None = None,
                 policy_kwargs: dict[str, Any] | None = None,
                 tensorboard_log: str | None = None, verbose: int = 0, seed: int | None = None,
                 device: str = "auto", _init_setup_model: bool = True, **kwargs: Any) -> None:
        if kwargs:
            raise TypeError(moved_keywords_message(type(self).__name__, kwargs, _planner_keywords(type(self))))
        if isinstance(policy, str) and policy not in self.policy_aliases:
            raise ValueError(f"unknown policy {policy!r}; {type(self).__name__} takes {sorted(self.policy_aliases)}")
        if isinstance(env, str):  # a game id, built-in or third-party: made here for a clear error
            env = make_team_env(env)
        seed = check_seed(seed)
        # SB3's learning_rate is an optimiser's; the planners have none (alpha is Eq. 1's)
        super().__init__(policy, env, learning_rate=alpha, policy_kwargs=policy_kwargs,
                         tensorboard_log=tensorboard_log, verbose=verbose, device=device, seed=seed,
                         support_multi_env=False, supported_action_spaces=(spaces.MultiDiscrete,))
        self.policy_steps = check_positive_int("policy_steps", policy_steps)
        self.alpha = check_probability("alpha", alpha)
        self.rollout = RolloutConfig.of(rollout, "rollout")
        self.learning = LearningConfig.of(learning, "learning")
        self.gamma = gamma
        self.epsilon = epsilon
        # validated by SearchConfig
        self.search_kwargs = dict(horizon=horizon, n_simulations=n_simulations, n_rollouts=n_rollouts,
                                  exploration=exploration, gamma=gamma, epsilon=epsilon)
        if _init_setup_model:
            self._setup_model()

    # the paper's search parameters, as given (SearchConfig holds them for the search)
    horizon = property(lambda self: self.search_kwargs["horizon"], doc="H, the UCT horizon.")
    n_simulations = property(lambda self: self.search_kwargs["n_simulations"], doc="Simulations per search.")
    n_rollouts = property(lambda self: self.search_kwargs["n_rollouts"], doc="M, roll-outs per expanded successor.")
    exploration = property(lambda self: self.search_kwargs["exploration"], doc="C of Eq. 8.")

    # ------------------------------------------------------------------ set-up
    def _make_rule(self) -> ExpansionRule:
        raise NotImplementedError

    def _setup_model(self) -> None:
        """Build what is not saved (search, game model) and, on a fresh agent, what is learned.
        ``load`` calls this after restoring the learned state, which it must keep."""
        if not hasattr(self, "_base_seed"):
            self._base_seed = int(self.seed) if self.seed is not None else int(np.random.SeedSequence().entropy % 2**63)
        self.set_random_seed(self.seed)
        self.search_config = SearchConfig(**self.search_kwargs, rollout_length=self.rollout.length,
                                          rollout_tail=self.rollout.tail, samples=self.learning.samples)
        self.rule = self._make_rule()
        self.game = self._game_of(self.env) if self.env is not None else None
        n_agents = len(self.action_space.nvec)
        n_actions = int(self.action_space.nvec[0])
        n_features = int(np.prod(self.observation_space.shape))
        if getattr(self, "policy", None) is None:  # a fresh agent, or a loaded one (its Q-hat comes next)
            self.policy = self.policy_class(n_agents, n_features, n_actions, seed=self._base_seed % 2**31, game=self.game,
                                            **self.policy_kwargs)
        if not hasattr(self, "datasets"):  # a fresh agent: nothing learned yet
            self.datasets = [AggregatedDataset(n_features) for _ in range(n_agents)]
            self.distinct = DistinctStates()
            self.expanded_total = 0
            self.iteration = 0
            self.simulator_transitions = 0
            self.cpu_seconds = 0.0
            self.history: list[dict[str, float]] = []
            self._completed_timesteps = 0
        self._search = CompiledUCTSearch(self.game, self.search_config, self.rule) if self.game is not None else None
        self._input_codes: dict[int, InputCodes] = {}  # derived from the datasets, rebuilt as they are used

    @staticmethod
    def _game_of(env: VecEnv) -> Scenario:
        try:
            game = env.get_attr("model")[0]
        except AttributeError:
            game = None
        if not isinstance(game, Scenario):
            raise ValueError(
                "a planner searches with the game's model: env must be a qcp_envs team env such as "
                f"gym.make('qcp/CoopNav-3-v0'), got {env.envs[0] if hasattr(env, 'envs') else env!r}"
            )
        return game

    def _excluded_save_params(self) -> list[str]:
        return list(self._NOT_SAVED)  # SB3's name for them; save() writes everything else as data

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return [], []  # no torch module of SB3's: the Q-functions are saved as their state_dicts

    def set_env(self, env, force_reset: bool = True) -> None:
        super().set_env(env, force_reset)
        self.game = self._game_of(self.env)
        self._search = CompiledUCTSearch(self.game, self.search_config, self.rule)

    # ------------------------------------------------------------------ acting
    def predict(self, observation: np.ndarray, state=None, episode_start=None, deterministic: bool = False):
        """Greedy joint action(s) ``argmax_a Q-hat_j(s, a)`` per agent for observation(s) of shape
        ``(n_features,)`` or ``(n_envs, n_features)``; epsilon-greedy when not ``deterministic``."""
        obs = np.asarray(observation, dtype=np.float64)
        n_features = self.policy.n_features
        if obs.ndim not in (1, 2) or obs.shape[-1] != n_features or not np.all(np.isfinite(obs)):
            raise ValueError(f"observation must be finite with shape ({n_features},) or (n_envs, {n_features}), "
                             f"got shape {obs.shape}")
        batch = obs.reshape(-1, n_features)
        if len(batch) == 0:  # an empty batch of observations: an empty batch of joint actions
            return np.empty((0, self.policy.n_agents), dtype=np.int64), state
        if deterministic:
            actions = self.policy.greedy(batch)
        else:
            actions = self.policy.epsilon_greedy(batch, np.random.default_rng(), self.epsilon)
        return (actions[0] if obs.ndim == 1 else actions), state

    def plan(self, state: np.ndarray, rng: np.random.Generator | None = None) -> np.ndarray:
        """The joint action the agents' searches recommend at a raw model state (e.g.
        ``env.unwrapped.state``): how the planner acts, and what ``learn`` executes. Slower than :meth:`predict`, and usually much better (docs/algorithm.md)."""
        return np.array([result.root_action for result in self.search(state, rng)], dtype=np.int64)

    def search(self, state: np.ndarray, rng: np.random.Generator | None = None) -> list:
        """Every agent's search from a raw model state, as :meth:`plan` runs them: one
        :class:`~qcp_agents.uct.SearchResult` per agent (its recommended ``root_action``, what its
        root admitted, valued and modelled in ``root``, its expanded-state counts)."""
        if self.game is None:
            raise ValueError("plan() searches with the game's model: load the agent with env= first")
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (self.game.state_dim,) or not np.all(np.isfinite(state)):
            raise ValueError(f"state must be a finite raw model state of shape ({self.game.state_dim},), "
                             f"got shape {state.shape}")
        rng = np.random.default_rng() if rng is None else rng
        return self._active_search().run_team(state, self.policy, rng, self.iteration + 1)

    def _active_search(self):
        """The search the next team step runs (Q-CP may admit every action for a while)."""
        return self._search

    @property
    def search_backend(self) -> str | None:
        """Which search the next iteration runs: ``"compiled"`` (the numba search, for a game with
        a compiled kernel, a team policy whose Q-hat exports one and a rule with a compiled form)
        or ``"python"`` (the reference search, the same results at about a fifteenth of the
        speed); None without an env. :meth:`search_backend_note` says why."""
        if self._search is None:
            return None
        return self._active_search().backend(self.policy, self.iteration + 1)

    def search_backend_note(self) -> str:
        """One line for a run's log: the search the next iteration runs, and why Python if it is."""
        if self._search is None:
            return "search: none (no env)"
        why = self._active_search().why_python(self.policy, self.iteration + 1)
        return "search: compiled (numba)" if why is None else f"search: python ({why})"

    # ------------------------------------------------------------------ learning
    def learn(self: SelfPlanner, total_timesteps: int, callback: MaybeCallback = None, log_interval: int = 1,
              tb_log_name: str | None = None, reset_num_timesteps: bool = True,
              progress_bar: bool = False) -> SelfPlanner:
        """Run iterations of Alg. 1 until ``total_timesteps`` team steps have been executed (the
        last iteration is completed). Returns ``self``.

        Callbacks: ``on_step`` after every executed team step (the agent is then inside an
        iteration that it has not committed); ``on_rollout_start`` / ``on_rollout_end`` around
        each iteration, ``on_rollout_end`` once the iteration is committed, so an agent saved
        there holds exactly ``num_timesteps`` timesteps."""
        check_positive_int("total_timesteps", total_timesteps)
        if self.env is None or self._search is None:
            raise ValueError("this agent has no environment: pass env= to load() or call set_env() before learn()")
        # a checkpoint taken mid-iteration resumes from the last completed iteration
        self.num_timesteps = self._completed_timesteps
        total_timesteps, callback = self._setup_learn(total_timesteps, callback, reset_num_timesteps,
                                                      tb_log_name or type(self).__name__, progress_bar)
        if reset_num_timesteps:
            self._completed_timesteps = 0
        callback.on_training_start(locals(), globals())
        if self.verbose >= 1:
            print(self.search_backend_note())
        keep_going = True
        while keep_going and self.num_timesteps < total_timesteps:
            callback.on_rollout_start()
            keep_going = self._run_iteration(callback)
            if log_interval is not None and self.iteration % log_interval == 0:
                log_iteration(self.logger, {**self.history[-1], "iterations": self.iteration}, self.num_timesteps)
            if self.verbose >= 1:
                h = self.history[-1]
                print(f"iteration {self.iteration}: reward {h['normalized_reward']:.3f}, expanded "
                      f"{h['expanded_states']:.0f} (+{h['new_expanded_states']:.0f}), distinct states "
                      f"{h['distinct_states']:.0f}, {h['iteration_time']:.2f}s")
            # the iteration is committed (and logged): the one point where a saved agent holds
            # exactly num_timesteps (== _completed_timesteps); checkpoint callbacks save here
            callback.on_rollout_end()
        callback.on_training_end()
        return self

    def _iteration_rng(self, iteration: int) -> np.random.Generator:
        return np.random.default_rng([self._base_seed, iteration])

    def _run_iteration(self, callback: BaseCallback) -> bool:
        """One iteration of Alg. 1 (T team steps, each searched by every agent, then executed).
        Returns False when a callback asked to stop."""
        start, cpu_start = time.perf_counter(), time.process_time()
        iteration = self.iteration + 1
        rng = self._iteration_rng(iteration)
        self.env.seed(int(rng.integers(2**31)))
        self._last_obs = self.env.reset()
        tally = _IterationTally()
        tally.visited_keys.extend(self._state_keys(self._last_obs))  # the start state
        samples: list[list] = [[] for _ in range(self.policy.n_agents)]
        executed: list[tuple] = []  # (state, executed joint action, reward, episode ended, features after or None)
        keep_going = True
        for _ in range(self.policy_steps):
            state = self.env.get_attr("state")[0]
            joint = self._search_step(state, rng, iteration, samples, tally)
            new_obs, rewards, dones, infos = self.env.step(joint[None])  # SB3's names: callbacks read them
            if self.learning.executed_returns:
                executed.append(self._executed_step(state, rewards[0], dones[0], infos[0]))
            tally.transitions += 1
            tally.visited_keys.extend(self._state_keys(new_obs))  # after a done: the next episode's start
            if dones[0] and infos[0].get("terminal_observation") is not None:
                tally.visited_keys.extend(self._state_keys(infos[0]["terminal_observation"]))
            self.num_timesteps += 1
            tally.rewards.append(float(rewards[0]))
            tally.successes += int(bool(dones[0]) and bool(infos[0].get("is_success", False)))
            self._update_info_buffer(infos, dones)
            self._last_obs = new_obs
            callback.update_locals(locals())
            if not callback.on_step():
                keep_going = False
                break
        for agent, edges in self._executed_samples(executed).items():
            samples[agent].extend(edges)
        tally.refit_time += self._commit_samples(dict(enumerate(samples)), iteration)
        self._close_iteration(iteration, tally, time.perf_counter() - start, time.process_time() - cpu_start)
        return keep_going

    def _state_keys(self, observations) -> list[bytes]:
        """The state keys (:class:`~qcp_envs.metrics.DistinctStates`) of team observations (the
        team env's observation is the feature vector)."""
        features = np.asarray(observations, dtype=np.float64).reshape(-1, self.game.n_features)
        return [row.tobytes() for row in self.game.feature_keys(features)]

    def _executed_step(self, state: np.ndarray, reward: float, done: bool, info: dict) -> tuple:
        """What ``learning.executed_returns`` keeps of an executed step: the state, the joint action
        the robots executed (after slips), the reward, whether the episode ended there, and the
        features after it (None after a success, which is absorbing; a truncated episode's last
        observation)."""
        success = bool(done) and bool(info.get("is_success", False))
        if not done:
            after = self.game.features(self.env.get_attr("state")[0][None])[0]
        else:  # the env was reset: a truncation bootstraps from its last observation
            after = None if success else np.asarray(info["terminal_observation"], dtype=np.float64)
        return state, np.asarray(info["executed_action"], dtype=np.int64), float(reward), bool(done), after

    def _executed_samples(self, executed: list[tuple]) -> dict[int, list[Edge]]:
        """Every agent's sample of every executed step with its ``n``-step return along the executed
        steps of its episode (``learning.executed_returns = n``)."""
        n, gamma = self.learning.executed_returns, self.gamma
        out: dict[int, list[Edge]] = {agent: [] for agent in range(self.policy.n_agents)}
        for t, (state, joint, _, _, _) in enumerate(executed):
            ret, k = 0.0, 0
            for _, _, reward, ended, _ in executed[t:t + n]:
                ret += gamma**k * reward
                k += 1
                if ended:  # the return stays within its episode
                    break
            last_reward = executed[t + k - 1][2]
            after = executed[t + k - 1][4]
            terminal = after is None
            features = self.game.features(state[None])[0]
            after = np.zeros_like(features) if terminal else after
            for agent in out:
                out[agent].append(Edge(features, int(joint[agent]), ret, after, terminal, ret, steps=k,
                                       last_reward=last_reward))
        return out

    def _search_step(self, state: np.ndarray, rng: np.random.Generator, iteration: int, samples: list[list],
                     tally: "_IterationTally") -> np.ndarray:
        """Every agent's search from ``state``; their edges join ``samples`` (and are committed
        as ``learning.refit`` says). Returns the joint action the searches recommend."""
        refit = self.learning.refit
        n_agents = self.policy.n_agents
        planned = np.zeros(n_agents, dtype=np.int64)  # what plan(state) returns, with the samples kept
        search = self._active_search()
        if refit == "search":  # Alg. 1 as written: each search sees the refit after the previous one
            results = (search.run(state, agent, self.policy, rng, iteration) for agent in range(n_agents))
        else:  # Q-hat is fixed during the team step: the agents' searches run in lockstep
            results = search.run_team(state, self.policy, rng, iteration)
        for agent, result in enumerate(results):
            planned[agent] = result.root_action
            tally.add(result)
            samples[agent].extend(result.samples)
            if refit == "search":
                tally.refit_time += self._commit_samples({agent: samples[agent]}, iteration)
                samples[agent].clear()
        if refit == "step":
            tally.refit_time += self._commit_samples(dict(enumerate(samples)), iteration)
            for agent_samples in samples:
                agent_samples.clear()
        return planned

    def _close_iteration(self, iteration: int, tally: "_IterationTally", seconds: float, cpu: float) -> None:
        """Count the iteration's states and transitions and append its history entry
        (qcp_envs.metrics defines every key)."""
        new_distinct = self.distinct.add(tally.visited_keys)
        self.expanded_total += tally.expanded
        self.simulator_transitions += tally.transitions
        self.cpu_seconds += cpu
        self.iteration = iteration
        self._completed_timesteps = self.num_timesteps
        self.history.append({
            "iteration": iteration,
            "timesteps": self.num_timesteps,
            "normalized_reward": float(np.mean(tally.rewards)),
            "distinct_states": len(self.distinct),
            "new_distinct_states": new_distinct,
            "simulator_transitions": self.simulator_transitions,
            "cpu_seconds": self.cpu_seconds,
            "iteration_time": seconds,
            "expanded_states": self.expanded_total,  # the paper's count, accumulated over iterations
            "new_expanded_states": tally.expanded,  # expanded in this iteration (the figures' grey tops)
            "dataset_size": len(self.datasets[0]),
            "nodes_expanded": tally.expansions,
            "successes": tally.successes,
            "refit_time": tally.refit_time,
        })

    def _commit_samples(self, samples: dict[int, list], iteration: int) -> float:
        """Eq. 1 targets for each agent's searched transitions (with the current ``Q-hat``),
        aggregated into ``D_agent``; then every such agent's ``Q-hat`` is refit on its whole
        dataset, all in one :meth:`QPolicy.fit_inputs` (its inputs the relabel's coded rows).
        Returns the seconds spent."""
        start = time.perf_counter()
        jobs = []
        for agent, edges in samples.items():
            if not edges:
                continue
            data = self.datasets[agent]
            data.extend(
                iteration,
                features=np.stack([e.features for e in edges]),
                actions=np.array([e.action for e in edges], dtype=np.int64),
                rewards=np.array([e.reward for e in edges]),
                next_features=np.stack([e.next_features for e in edges]),
                next_terminal=np.array([e.next_terminal for e in edges]),
                search_values=np.array([e.value for e in edges]),
                steps=np.array([e.steps for e in edges], dtype=np.int64),
                last_rewards=np.array([e.reward if e.last_reward is None else e.last_reward for e in edges]),
                targets=np.zeros(len(edges)),
            )
            if not self.learning.learn_values:  # the ablation: Q-hat stays the paper's Q^0 = 0
                continue
            # Eq. 1 relabelled: every sample's target with the current Q-hat (the samples keep r and s')
            data.targets[:] = self._q_targets(agent, data, slice(None))
            # the inputs as codes into the relabel's table of distinct rows (no afterstate recomputed)
            jobs.append((agent, self._input_codes[agent].inputs(), data.features, data.actions, data.targets))
        if jobs:
            self.policy.fit_inputs(jobs)
        return time.perf_counter() - start

    def _q_targets(self, agent: int, data: AggregatedDataset, rows: slice) -> np.ndarray:
        """Eq. 1 for ``rows`` of agent ``agent``'s dataset with the current ``Q-hat``."""
        codes = self._input_codes
        if agent not in codes or len(codes[agent]) > len(data):  # new, loaded, or the dataset was replaced
            codes[agent] = InputCodes()
        codes[agent].extend(self.policy, agent, data)
        q_sa, q_next = codes[agent].values(self.policy, agent, data, rows)
        return q_learning_targets(data, rows, q_sa, q_next, self.alpha, self.gamma, self.learning.target)

    # ------------------------------------------------------------------ persistence
    #: attributes that are rebuilt on load, never saved: the game and the search (from the env),
    #: what SB3 excludes, and what is saved in a form of its own (policy, datasets, states)
    _NOT_SAVED = ("game", "_search", "rule", "search_config", "_input_codes", "env", "_logger", "_custom_logger",
                  "device", "_vec_normalize_env", "replay_buffer", "rollout_buffer", "_episode_storage", "lr_schedule",
                  "policy", "policy_class", "observation_space", "action_space", "datasets", "distinct",
                  "_saved_game_fingerprint")

    def save(self, path, exclude=None, include=None) -> None:
        """Write the agent as a model file of data (qcp_agents.serialization: one JSON document and
        one ``.npz`` of arrays, no pickle): its settings, counters and history, every agent's
        aggregated dataset and fitted ``Q-hat``, and the distinct states visited. ``exclude`` / ``include``
        as in SB3 (attributes to leave out, or to keep that would be left out)."""
        skip = set(self._NOT_SAVED).union(exclude or ()).difference(include or ())
        arrays: dict[str, np.ndarray] = {}
        attributes = {k: v for k, v in vars(self).items() if k not in skip}
        document = {
            "format": FORMAT_TAG,
            "class": type(self).__name__,
            "policy": self.policy_class.__name__,
            "env_id": self._env_id(),
            "game_fingerprint": self._game_fingerprint(),
            "observation_space": encode({"low": self.observation_space.low, "high": self.observation_space.high},
                                        arrays, "observation_space"),
            "action_nvec": [int(n) for n in self.action_space.nvec],
            "attributes": encode(attributes, arrays, "attributes"),
            "q_functions": encode(self.policy.state_dict(), arrays, "q_functions"),
            "datasets": encode([vars(d) for d in self.datasets], arrays, "datasets"),
            "distinct_states": encode(self.distinct.key_array(), arrays, "distinct_states"),
        }
        write_model_file(path, document, arrays)

    def _env_id(self) -> str | None:
        """The gymnasium id of the agent's game (None when it was made without one)."""
        if self.env is None:
            return getattr(self, "_saved_env_id", None)
        try:
            spec = self.env.get_attr("spec")[0]
        except AttributeError:
            spec = None
        return getattr(spec, "id", None) or getattr(self, "_saved_env_id", None)

    def _game_fingerprint(self) -> str | None:
        """:func:`~qcp_envs.versions.model_digest` of the agent's game (a load by the file's
        own id checks it: a game changed under its id is refused), else the one it was loaded with."""
        if getattr(self, "game", None) is not None:
            return model_digest(self.game)
        return getattr(self, "_saved_game_fingerprint", None)

    @classmethod
    def load(cls: type[SelfPlanner], path: str | pathlib.Path | io.BufferedIOBase, env=None, device="auto",
             custom_objects=None, print_system_info=False, force_reset=True, **kwargs) -> SelfPlanner:
        """Load an agent written by :meth:`save`. The file is read as data only (its format tag
        first, arrays without pickle): a file that is not such an agent (truncated, corrupted,
        another library's, the pickled format 1) gets a ValueError that names it and why.
        ``env``: the team env (or its id) to act and learn in; by default the game the agent was
        saved with. ``kwargs`` override saved attributes, as SB3's ``load`` does."""
        document, arrays = read_model_file(path, (FORMAT_TAG, FORMAT_V3, FORMAT_V2), what="planner")
        name = getattr(path, "name", path)
        saved_class = document.get("class")
        known = {c.__name__: c for c in _subclasses(UCTPlanner)}
        if not isinstance(saved_class, str) or saved_class not in known or not issubclass(known[saved_class], cls):
            raise ModelFileError(f"cannot load {name!r} as a {cls.__name__}: it holds a {excerpt(saved_class)}")
        policies = {c.__name__: c for c in _subclasses(QPolicy)}
        if not isinstance(document.get("policy"), str) or document["policy"] not in policies:
            raise ModelFileError(f"cannot load {name!r}: its policy {excerpt(document.get('policy'))} is not a "
                                 f"qcp-bench QPolicy ({', '.join(sorted(policies))})")
        game = None  # the caller's env= is their choice: only a game made from the file's own id is compared
        if env is None:
            if not document.get("env_id"):
                raise ModelFileError(f"cannot load {name!r} without env=: it records no game id")
            try:  # an id from a file: registered, never a module to import
                env_id = check_file_env_id(document["env_id"], f"cannot load {name!r} without env=",
                                           remedy="retrain, or pass env= knowingly")
            except ValueError as exc:
                raise ModelFileError(str(exc)) from None
            try:
                env = make_team_env(env_id)
            except Exception as exc:
                raise ModelFileError(f"cannot load {name!r} without env=: its game {env_id!r} cannot be "
                                     f"made here ({excerpt(str(exc), 200)}); pass env=") from None
            game = env.unwrapped.model
        elif isinstance(env, str):  # a game id, as the constructor takes
            env = make_team_env(env)
        try:  # files saved before 0.2.0 have none
            fingerprint = check_saved_fingerprint(document.get("game_fingerprint"), game, f"cannot load {name!r}",
                                                  document.get("env_id"))
        except ValueError as exc:
            raise ModelFileError(str(exc)) from None
        cls_of_file = known[saved_class]
        try:
            attributes = decode(document["attributes"], arrays)
            if document["format"] == FORMAT_V2:
                attributes = cls_of_file._from_format_2(attributes, name)
            if document["format"] in (FORMAT_V2, FORMAT_V3):
                attributes = _upgrade_metrics(attributes)
            model = cls_of_file._from_saved_settings(policies[document["policy"]], attributes, name)
            q_states = decode(document["q_functions"], arrays)
            datasets = decode(document["datasets"], arrays)
            distinct = decode(document["distinct_states" if document["format"] == FORMAT_TAG else "explored"], arrays)
        except ModelFileError as exc:  # the decoders' own errors do not know the file's name
            raise _naming(exc, name) from None
        except Exception as exc:  # whatever the file's contents break: the file's fault, named
            raise ModelFileError(f"cannot load {name!r}: its contents are not a {saved_class} "
                                 f"({type(exc).__name__}: {excerpt(str(exc), 200)})") from None
        model._override(kwargs)  # the caller's, checked as the constructor's (their errors are the caller's)
        try:
            cls_of_file._restore(model, document, arrays, datasets, distinct, env, device, force_reset, name)
            model.policy.load_state_dict(q_states)
            for agent, dataset in enumerate(model.datasets):  # where Q-hat has data (support_radius), from the data
                model.policy.update_support(agent, dataset.features, dataset.actions)
        except ModelFileError as exc:
            raise _naming(exc, name) from None
        except Exception as exc:
            raise ModelFileError(f"cannot load {name!r}: its contents are not a {saved_class} "
                                 f"({type(exc).__name__}: {excerpt(str(exc), 200)})") from None
        model._saved_game_fingerprint = fingerprint
        return model

    #: the counters a saved planner holds: whole numbers >= 0 (1 for the sizes), at most MAX_SAVED_COUNTER
    _COUNTERS: ClassVar[dict[str, int]] = {
        "num_timesteps": 0, "_total_timesteps": 0, "_num_timesteps_at_start": 0, "_episode_num": 0, "_n_updates": 0,
        "_completed_timesteps": 0, "iteration": 0, "simulator_transitions": 0, "expanded_total": 0, "_base_seed": 0,
        "n_envs": 1, "_stats_window_size": 1, "verbose": 0}

    @classmethod
    def _from_saved_settings(cls, policy: type[QPolicy], attributes: dict[str, Any], name: Any) -> "UCTPlanner":
        """A planner built from a file's settings by the constructor itself, so they pass the
        constructor's own checks (and the search's, :class:`SearchConfig`) before anything runs;
        then its other saved attributes (counters, history, generators) restored. A
        :class:`ModelFileError` names the file and the setting. Run-time paths are the caller's:
        the saved ``tensorboard_log`` is dropped (``load(..., tensorboard_log=...)`` sets one)."""
        if not isinstance(attributes, dict):
            raise ModelFileError(f"cannot load {name!r}: its attributes are not a mapping")
        foreign = sorted(k for k in attributes if not isinstance(k, str) or k in cls._NOT_SAVED or hasattr(cls, k))
        if foreign:
            raise ModelFileError(f"cannot load {name!r}: it sets {excerpt(foreign[0])}, which is not a saved "
                                 "attribute of a planner")
        search = attributes.get("search_kwargs")
        if not isinstance(search, dict) or sorted(search) != sorted(cls.SEARCH_KEYWORDS):
            raise ModelFileError(f"cannot load {name!r}: its search_kwargs are not the search's settings "
                                 f"({', '.join(cls.SEARCH_KEYWORDS)})")
        settings = {key: search[key] if key in cls.SEARCH_KEYWORDS else attributes[key]
                    for key in _planner_keywords(cls)
                    if (key in cls.SEARCH_KEYWORDS or key in attributes) and key not in ("tensorboard_log", "device")}
        for key in ("gamma", "epsilon"):
            if key in attributes and not (attributes[key] == search[key]):
                raise ModelFileError(f"cannot load {name!r}: its {key} {excerpt(attributes[key])} is not its search's "
                                     f"{excerpt(search[key])}")
        for key, minimum in cls._COUNTERS.items():
            if key in attributes:
                try:
                    if check_positive_int(key, attributes[key], minimum) > MAX_SAVED_COUNTER:
                        raise ValueError(f"{key} must be at most {MAX_SAVED_COUNTER:,} (a 64-bit count), got "
                                         f"{excerpt(attributes[key])}")
                except ValueError as exc:
                    raise ModelFileError(f"cannot load {name!r}: {excerpt(str(exc), 200)}") from None
        history = attributes.get("history", [])
        if not isinstance(history, list) or not all(isinstance(h, dict) for h in history):
            raise ModelFileError(f"cannot load {name!r}: its history is not a list of mappings")
        try:  # the constructor's checks, then the search's
            model = cls(policy, None, _init_setup_model=False, **settings)
            rollout, learning = model.rollout, model.learning
            SearchConfig(**search, rollout_length=rollout.length, rollout_tail=rollout.tail, samples=learning.samples)
        except (ValueError, TypeError) as exc:
            raise ModelFileError(f"cannot load {name!r}: a saved setting is refused: {excerpt(str(exc), 200)}") from None
        model.__dict__.update(attributes)
        model.tensorboard_log = None  # where learn() writes is the caller's choice, never the file's
        return model

    @classmethod
    def _restore(cls, model: "UCTPlanner", document: dict[str, Any], arrays: Any, datasets: Any, distinct: Any,
                 env: Any, device: Any, force_reset: bool, name: Any) -> None:
        """The spaces, datasets, distinct states and env of a loaded planner (the rest of :meth:`load`)."""
        bounds = decode(document["observation_space"], arrays)
        model._saved_env_id = document.get("env_id")
        model.observation_space = spaces.Box(bounds["low"], bounds["high"], dtype=bounds["low"].dtype)
        model.action_space = spaces.MultiDiscrete(document["action_nvec"])
        model.device = get_device(device)
        n_features = int(np.prod(model.observation_space.shape))
        if not isinstance(datasets, list) or len(datasets) != len(model.action_space.nvec):
            raise ModelFileError(f"cannot load {name!r}: it holds {excerpt(datasets, 40)} datasets, not one per agent "
                                 f"({len(model.action_space.nvec)})")
        model.datasets = [AggregatedDataset.from_columns(columns, n_features) for columns in datasets]
        model.distinct = DistinctStates.from_key_array(distinct)
        try:  # SB3's set_env: the env's spaces must be the saved ones
            BaseAlgorithm.set_env(model, env, force_reset=force_reset)
        except ValueError as exc:
            raise ModelFileError(f"cannot load {name!r} into this env: {exc}") from None
        model.policy = None
        model._setup_model()  # the search and the game from the env, the policy from its settings

    @classmethod
    def _from_format_2(cls, attributes: dict[str, Any], name: Any) -> dict[str, Any]:
        """A format-2 file's attributes in today's settings, with the behaviour they were saved
        with (its keywords through :func:`~qcp_agents.migration.upgrade_keywords`); a
        ModelFileError naming the format when the file used a knob that is gone."""
        attributes = dict(attributes)
        earlier = dict(attributes.pop("search_kwargs"))
        for key in ("n_steps", "target", "refit", "learn_values", "relabel", "execute"):
            if key in attributes:
                earlier[key] = attributes.pop(key)
        settings = cls._upgrade_format_2(earlier, name)
        attributes["policy_steps"] = settings.pop("policy_steps")
        attributes["rollout"] = RolloutConfig.of(settings.pop("rollout", None), "rollout")
        attributes["learning"] = LearningConfig.of(settings.pop("learning", None), "learning")
        attributes["search_kwargs"] = settings  # horizon, n_simulations, n_rollouts, exploration, gamma, epsilon
        return attributes

    @staticmethod
    def _upgrade_format_2(earlier: dict[str, Any], name: Any) -> dict[str, Any]:
        try:
            return upgrade_keywords(earlier)
        except ValueError as exc:
            raise ModelFileError(f"cannot load {name!r}: it is a format-2 planner ({FORMAT_V2}) saved with {exc}: "
                                 f"formats 3 and 4 ({FORMAT_TAG}) no longer have it; qcp-bench at commit 69449e6 (before "
                                 "issue 25's keywords) loads it") from None

    def _override(self, overrides: dict[str, Any]) -> None:
        """``load``'s keyword overrides, checked as the constructor checks them: a paper parameter
        or a settings object replaces the saved one; any other name sets that attribute (SB3's
        ``load(..., **kwargs)``)."""
        moved = [key for key in overrides if key in KEYWORD_MOVES or key in REMOVED_KEYWORDS]
        if moved:
            raise TypeError(moved_keywords_message(f"{type(self).__name__}.load", moved, _planner_keywords(type(self))))
        for key, value in overrides.items():
            if key in self.SETTINGS:
                setattr(self, key, self.SETTINGS[key].of(value, key))
            elif key in self.SEARCH_KEYWORDS:
                self.search_kwargs[key] = value  # SearchConfig checks it when the search is rebuilt
                if key in ("gamma", "epsilon"):
                    setattr(self, key, value)
            elif key == "policy_steps":
                self.policy_steps = check_positive_int("policy_steps", value)
            elif key in ("alpha", "lambda_0", "eps_admissible"):
                setattr(self, key, check_probability(key, value))
            else:
                setattr(self, key, value)

    # ------------------------------------------------------------------ parameters (SB3's surface)
    def get_parameters(self) -> dict[str, dict]:
        """The learned parameters, as SB3's ``get_parameters``: ``{"policy": {"q_functions.0": ...,
        "q_functions.1": ...}}``, agent ``j``'s fitted ``Q-hat_j`` as
        :meth:`~qcp_agents.q_functions.QFunction.state_dict` (a deep copy). :meth:`set_parameters`
        takes it back, on this agent or another one of the same game."""
        return {"policy": self.policy.state_dict()}

    def set_parameters(self, load_path_or_dict: str | pathlib.Path | io.BufferedIOBase | dict, exact_match: bool = True,
                       device="auto") -> None:
        """Load Q-functions from :meth:`get_parameters`'s dict or from a file written by :meth:`save`
        (SB3's ``set_parameters``). With ``exact_match=False`` a dict may hold only some agents; an
        empty one (what SB3's ``load`` passes: the file has no torch parameters) changes nothing."""
        if isinstance(load_path_or_dict, dict):
            params = load_path_or_dict
            if not params:
                return
        else:  # a file saved by this class of planner, checked as load() checks it
            params = type(self).load(load_path_or_dict, device=device).get_parameters()
        unknown = sorted(set(params) - {"policy"})
        if unknown or (exact_match and "policy" not in params):
            raise ValueError(f"parameters must be {{'policy': ...}} as get_parameters() returns, got keys {sorted(params)}")
        if "policy" in params:
            self.policy.load_state_dict(params["policy"], strict=exact_match)

    def q_function(self, agent: int | str) -> AgentQFunction:
        """Agent ``agent``'s learned ``Q-hat`` (its index or its name, e.g. ``"robot_0"``):
        ``mean, var = model.q_function("robot_0").predict(features)`` gives the value of every
        action and its variance, ``(B, n_actions)`` each, for ``(B, n_features)`` team features;
        ``.approximator`` is the fitted approximator itself."""
        n = self.policy.n_agents
        if isinstance(agent, str):
            names = list(self.game.agent_names) if self.game is not None else []
            if agent not in names:
                raise ValueError(f"unknown agent {agent!r}; the agents are "
                                 f"{names or 'unknown without an env: use an index in [0, ' + str(n - 1) + ']'}")
            agent = names.index(agent)
        if isinstance(agent, bool) or not isinstance(agent, (int, np.integer)) or not 0 <= agent < n:
            raise ValueError(f"agent must be an agent name or an index in [0, {n - 1}], got {agent!r}")
        return AgentQFunction(self.policy, int(agent))
