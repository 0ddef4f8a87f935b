"""The model-free comparators: Stable-Baselines3 DQN and PPO on the qcp games, logging the same
metrics as the planners.

Three algorithms enter the factory (:func:`baselines.make_agent`):

* ``"dqn"`` -- :class:`BenchDQN`, SB3 DQN on the Gymnasium team env with the joint action flattened
  to one ``Discrete(n_actions ** n_agents)`` action (:class:`~qcp_envs.team_env.FlattenJointAction`);
* ``"ppo"`` -- :class:`BenchPPO`, SB3 PPO on the team env's ``MultiDiscrete`` joint action (one
  categorical head per robot, one shared torso: a centralised controller);
* ``"ppo-shared"`` -- :class:`SharedPPO`, per-robot PPO with parameter sharing: the PettingZoo
  parallel env of the same game is turned into a vector env whose rows are the robots
  (SuperSuit), every robot sees the team features plus a one-hot of its index and one network acts
  for all of them (decentralised execution).

Every agent *is* the SB3 model (a thin subclass): ``learn``, ``predict``, ``save``, ``Cls.load(path,
env=...)``, callbacks and ``evaluate_policy`` work as in SB3. What the subclasses add:

* the env may be a qcp team env or its gym id (``"qcp/CoopNav-3-v0"``); the right wrapping
  (flattening, vectorising, the PettingZoo conversion) is done by ``__init__``, ``set_env`` and
  ``load``;
* :class:`BenchMetricsCallback` is attached by ``learn``: every ``log_every`` team steps (one
  "iteration" of a learner) it writes the benchmark's shared TensorBoard tags
  (:data:`qcp_agents.metrics.TAGS`) and appends a dict with the planners' keys to ``agent.history``;
* :meth:`predict_joint` maps team observations to joint actions of the team env, for every agent
  the same way (``predict`` keeps SB3's meaning: actions of the agent's own env);
* for every algorithm of the benchmark a "timestep" is one team step: ``SharedPPO.learn`` counts
  team steps, although SB3 inside it counts one transition per robot.

See ``docs/baselines.md`` for the design and the tuned hyperparameters.
"""

from __future__ import annotations

import copy
import errno
import inspect
import io
import pathlib
import time
import warnings
from typing import Any, Callable, ClassVar, TypeVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.buffers import NStepReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, ConvertCallback
from stable_baselines3.common.logger import Logger, TensorBoardOutputFormat
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.utils import set_random_seed as sb3_set_random_seed
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper, VecMonitor
from stable_baselines3.common.monitor import Monitor

import qcp_envs  # noqa: F401  (registers the games)
from baselines.registry import register
from qcp_agents.metrics import HISTORY_KEYS, ExploredStates, log_iteration
from qcp_agents.planner import model_file_missing
from qcp_envs.core import Scenario
from qcp_envs.checks import accepted_params, check_positive_int, reject_unknown
from qcp_envs.parallel_env import CooperativeParallelEnv
from qcp_envs.team_env import FlattenJointAction, TeamEnv

SelfAgent = TypeVar("SelfAgent", bound="BenchAgentMixin")

#: team steps per logged "iteration" of a learner (see :class:`BenchMetricsCallback`).
DEFAULT_LOG_EVERY = 500
#: the format tag of a learner's model file (SB3's zip, read without unpickling: :meth:`BenchAgentMixin.load`)
BENCH_FORMAT = "qcp-bench/sb3-learner/1"
#: serialized entries of an SB3 zip that are rebuilt (or reset) on load instead of unpickled
_REBUILT_ON_LOAD = ("_last_obs", "_last_episode_starts", "_last_original_obs", "ep_info_buffer",
                    "ep_success_buffer", "lr_schedule", "exploration_schedule", "replay_buffer_class",
                    "rollout_buffer_class", "action_noise")
#: serialized entries that SB3 converts from a plain value at set-up: that value is kept at construction
_SCHEDULES = ("train_freq", "clip_range", "clip_range_vf")



# ---------------------------------------------------------------------------------------------- envs
def _make_team_env(env_id: str) -> gym.Env:
    if not isinstance(env_id, str):
        raise ValueError(f"env must be a qcp team env or a game id, got {env_id!r}")
    return qcp_envs.make_team_env(env_id)  # any registered qcp game, built-in or not


def find_game(env: Any) -> Scenario | None:
    """The :class:`~qcp_envs.core.Scenario` under a team env, a PettingZoo env, an SB3 VecEnv of
    either (DummyVecEnv, SuperSuit's) or any stack of wrappers; None if there is none."""
    seen: set[int] = set()
    todo = [env]
    while todo:
        obj = todo.pop()
        if obj is None or id(obj) in seen:
            continue
        seen.add(id(obj))
        model = getattr(obj, "__dict__", {}).get("model")
        if isinstance(model, Scenario):
            return model
        for name in ("venv", "env", "par_env", "aec_env"):
            inner = getattr(obj, "__dict__", {}).get(name)
            if inner is not None:
                todo.append(inner)
        for name in ("envs", "vec_envs"):
            inner = getattr(obj, "__dict__", {}).get(name)
            if isinstance(inner, (list, tuple)) and inner:
                todo.append(inner[0])
    return None


def _team_env_of(env: Any) -> gym.Env:
    """A Gymnasium team env from a game id or a team env (possibly wrapped)."""
    if isinstance(env, str):
        return _make_team_env(env)
    if isinstance(env, gym.Env) and isinstance(env.unwrapped, TeamEnv):
        return env
    raise ValueError(
        "env must be a qcp game's Gymnasium team env (gym.make('qcp/CoopNav-3-v0')) or its id, "
        f"got {env!r}"
    )


def _copies(env: Any, n_envs: int) -> list[Callable[[], gym.Env]]:
    """``n_envs`` independent env factories: the id is made afresh, an instance is used as the first
    env and deep-copied (or rebuilt on its game model if it cannot be copied) for the others."""
    if isinstance(env, str):
        _make_team_env(env)  # validate once, clearly
        return [lambda: gym.make(env) for _ in range(n_envs)]
    first = _team_env_of(env)

    def copy_of() -> gym.Env:
        try:
            return copy.deepcopy(first)
        except Exception:  # e.g. a physics client: the model is stateless, share it
            return TeamEnv(first.unwrapped.model)

    return [lambda: first] + [copy_of for _ in range(n_envs - 1)]


def make_team_vec_env(env: Any, n_envs: int = 1, flatten: bool = False) -> VecEnv:
    """The DummyVecEnv DQN (``flatten=True``) or team PPO trains on, each env in a Monitor."""
    if isinstance(env, VecEnv):
        return env
    n_envs = check_positive_int("n_envs", n_envs)
    factories = _copies(env, n_envs)

    def wrap(factory: Callable[[], gym.Env]) -> Callable[[], gym.Env]:
        def make() -> gym.Env:
            e = factory()
            if flatten and isinstance(e.action_space, spaces.MultiDiscrete):
                e = FlattenJointAction(e)
            return Monitor(e)

        return make

    return VecAbsorbingSuccess(DummyVecEnv([wrap(f) for f in factories]))


try:
    from supersuit.vector.sb3_vector_wrapper import SB3VecEnvWrapper as _SB3VecEnvWrapper
except ImportError:  # pragma: no cover - supersuit is the optional dependency "ppo-shared"
    _SB3VecEnvWrapper = VecEnvWrapper


class _TruncationAwareSB3Wrapper(_SB3VecEnvWrapper):
    """SuperSuit's SB3 wrapper, also telling SB3 which dones are truncations (``max_cycles``) in
    ``info["TimeLimit.truncated"]`` (SuperSuit merges them into ``dones``), so PPO bootstraps them
    as it does on the team env."""

    def step_wait(self):
        observations, rewards, terminations, truncations, infos = self.venv.step_wait()
        terminations, truncations = np.asarray(terminations, dtype=bool), np.asarray(truncations, dtype=bool)
        for i, info in enumerate(infos):
            info["TimeLimit.truncated"] = bool(truncations[i] and not terminations[i])
        return observations, rewards, terminations | truncations, infos


def make_shared_vec_env(env: Any, n_envs: int = 1) -> VecEnv:
    """The SuperSuit vector env of per-robot PPO: ``n_envs`` copies of the game's PettingZoo parallel
    env, one row per robot (``n_envs * n_agents`` rows), in a VecMonitor.

    ``env`` is a game id, a team env (its game model is reused) or a qcp PettingZoo parallel env.
    """
    try:
        import supersuit as ss
    except ImportError as exc:
        raise ImportError("ppo-shared needs SuperSuit: pip install 'qcp-bench[ppo-shared]' "
                          "(or pip install supersuit)") from exc

    if isinstance(env, VecEnv):
        return env
    n_envs = check_positive_int("n_envs", n_envs)
    if isinstance(env, CooperativeParallelEnv):
        par = env
    else:
        team = _team_env_of(env)
        model = team.unwrapped.model
        name = getattr(model, "name", None)
        par = CooperativeParallelEnv(model, name=name)
    vec = ss.pettingzoo_env_to_vec_env_v1(par)
    vec = ss.concat_vec_envs_v1(vec, n_envs, num_cpus=0, base_class="stable_baselines3")
    with warnings.catch_warnings():  # SuperSuit's wrapper has no render_mode list: harmless
        warnings.filterwarnings("ignore", message=".*render_mode.*")
        return VecAbsorbingSuccess(VecMonitor(_TruncationAwareSB3Wrapper(vec.venv)))


class SB3VecEnv(VecEnv):
    """A Gymnasium ``VectorEnv`` as an SB3 ``VecEnv``, e.g. the batched vector env of a game::

        venv = SB3VecEnv(gym.make_vec("qcp/DoorPassing-v0", num_envs=8, vectorization_mode="vector_entry_point",
                                      autoreset_mode="SameStep"))
        PPO("MlpPolicy", VecMonitor(venv)).learn(10_000)

    SB3 resets an ended env within the step that ended it, so the vector env must autoreset in
    ``AutoresetMode.SAME_STEP``. Steps follow SB3's ``DummyVecEnv``: ``dones = terminated |
    truncated``; the info of an ended env is its last step's, with ``terminal_observation`` and
    ``TimeLimit.truncated``; seeds from :meth:`seed` apply at the next reset (env ``i`` gets
    ``seed + i``). Attributes and methods are the vector env's: ``get_attr(name)`` gives its value
    once per index, ``env_method`` calls it once.
    """

    def __init__(self, venv: gym.vector.VectorEnv) -> None:
        if not isinstance(venv, gym.vector.VectorEnv):
            raise ValueError(f"SB3VecEnv needs a gymnasium.vector.VectorEnv, got {venv!r}")
        mode = venv.metadata.get("autoreset_mode")
        if mode != gym.vector.AutoresetMode.SAME_STEP:
            raise ValueError(f"SB3VecEnv needs a vector env that autoresets in AutoresetMode.SAME_STEP (as SB3 does), "
                             f"got {mode}; make it with autoreset_mode='SameStep' "
                             "(gym.make_vec(..., vectorization_mode='vector_entry_point', autoreset_mode='SameStep'))")
        self.venv = venv
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._actions: np.ndarray | None = None

    def reset(self):
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        options = self._options[0]
        if any(o != options for o in self._options):
            raise ValueError(f"SB3VecEnv passes one options dict to the vector env, got different ones per env: "
                             f"{self._options}")
        obs, info = self.venv.reset(seed=seeds, options=options or None)
        self.reset_infos = _unbatch_info(info, self.num_envs)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        obs, rewards, terminated, truncated, info = self.venv.step(self._actions)
        terminated, truncated = np.asarray(terminated, dtype=bool), np.asarray(truncated, dtype=bool)
        dones = terminated | truncated
        infos = _unbatch_info(info, self.num_envs)
        if dones.any():
            finals = _unbatch_info(info["final_info"], self.num_envs)
            for i in np.flatnonzero(dones):
                self.reset_infos[i] = infos[i]  # the info of the reset that followed
                infos[i] = {**finals[i], "terminal_observation": info["final_obs"][i]}
        for i, entry in enumerate(infos):
            entry["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return obs, np.asarray(rewards, dtype=np.float32), dones, infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        value = getattr(self.venv, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> list[np.ndarray | None]:
        frames = self.venv.render()
        return [None] * self.num_envs if frames is None else list(frames)


def _unbatch_info(info: dict[str, Any], n: int) -> list[dict[str, Any]]:
    """Gymnasium's vector info (``key`` arrays with ``_key`` masks) as one dict per env, without
    the ``final_obs`` / ``final_info`` of ``SAME_STEP`` autoreset."""
    out: list[dict[str, Any]] = [{} for _ in range(n)]
    for key, value in info.items():
        if key.startswith("_") or key in ("final_obs", "final_info"):
            continue
        mask = info.get(f"_{key}", np.ones(n, dtype=bool))
        per_env = _unbatch_info(value, n) if isinstance(value, dict) else None
        for i in np.flatnonzero(mask):
            out[i][key] = per_env[i] if per_env is not None else value[i]
    return out


class VecAbsorbingSuccess(VecEnvWrapper):
    """Treats success as the planners do: an absorbing state that keeps paying its reward.

    The planners' Q-learning target (Eq. 1) values a terminal successor ``s'`` as ``r / (1 - gamma)``
    (absorbing); SB3 bootstraps a terminated step with 0, so with rewards in [0, 1] a learner would
    rather hover next to the goal than finish. When ``enabled``, the reward of a step that ended
    the episode by success (done, not truncated) becomes ``r / (1 - gamma)``, which is exactly the
    return of staying in ``s'`` forever. The env's own reward is kept in ``info["team_reward"]``
    (what the benchmark metrics and the Monitors report). Truncations (``max_cycles``) are not
    touched; SB3 bootstraps them through ``TimeLimit.truncated``.
    """

    def __init__(self, venv: VecEnv, gamma: float = 0.99, enabled: bool = True) -> None:
        super().__init__(venv)
        self.gamma = float(gamma)
        self.enabled = bool(enabled)

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        rewards = np.asarray(rewards, dtype=np.float32)
        for i, info in enumerate(infos):
            info["team_reward"] = float(rewards[i])
        if self.enabled:
            success = np.array([bool(d) and not info.get("TimeLimit.truncated", False)
                                for d, info in zip(dones, infos)])
            if success.any():
                rewards = rewards.copy()
                rewards[success] = rewards[success] / (1.0 - self.gamma)
        return obs, rewards, dones, infos


def _absorbing_wrapper(env: Any) -> VecAbsorbingSuccess | None:
    obj = env
    while obj is not None:
        if isinstance(obj, VecAbsorbingSuccess):
            return obj
        obj = getattr(obj, "venv", None)
    return None


def _concat_env(env: Any):
    """SuperSuit's ConcatVecEnv under ``env`` (what can be reset with a seed)."""
    obj = env
    while obj is not None:
        if hasattr(obj, "vec_envs"):
            return obj
        obj = getattr(obj, "venv", None)
    return None


# ---------------------------------------------------------------------------------------------- metrics
class BenchMetricsCallback(BaseCallback):
    """Writes the benchmark's shared metrics for an SB3 learner (attached by ``learn``).

    One *iteration* of a learner is a window of ``log_every`` team steps (env steps of the game,
    summed over the parallel envs; checked after every vector step, so a window closes at the first
    vector step that reaches it, and the last, possibly shorter, window is closed when ``learn``
    ends). At the end of each window the callback

    * computes ``normalized_reward``, the mean team reward per team step over the window (the
      reward the behaviour policy, exploration included, collected: in [0, 1] like the planners'),
      ``explored_states`` (distinct states the learner made the simulator visit over the agent's
      whole life), ``new_states`` (of those, first seen in this window), ``simulator_steps`` (team
      steps over the agent's life: a learner only steps the simulator by acting) and
      ``iteration_time`` (wall-clock seconds of the window, training updates included);
    * writes them with :func:`qcp_agents.metrics.log_iteration` (the tags of
      :data:`~qcp_agents.metrics.TAGS` and the reward-vs-explored/simulator-steps curves) at step
      ``timesteps`` (team steps of this ``learn``'s count), through a logger of its own that shares
      the agent's TensorBoard writer, so SB3's own ``rollout/`` and ``train/`` values are not
      flushed at the wrong step;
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

    # the agent (self.model) holds the state that outlives one learn(): history, explored, counters
    def _on_training_start(self) -> None:
        agent = self.model
        self.game = agent.game
        if self.game is None:
            raise ValueError("the agent's env has no qcp game model; cannot count explored states")
        self.rows_per_team = int(agent.rows_per_team_step)
        self.n_features = self.game.n_features
        formats = [f for f in self.model.logger.output_formats if isinstance(f, TensorBoardOutputFormat)]
        self.bench_logger = Logger(folder=None, output_formats=formats)
        self._start_window()
        last = getattr(agent, "_last_obs", None)
        if last is not None:
            self._window_new += agent.explored.add_key_rows(self._keys(np.asarray(last)))

    def _start_window(self) -> None:
        self._window_start = time.perf_counter()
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
        agent.simulator_steps += team_steps
        keys = [self._keys(new_obs)]
        for i in np.flatnonzero(dones)[:: self.rows_per_team]:
            terminal = infos[i].get("terminal_observation") if i < len(infos) else None
            if terminal is not None:
                keys.append(self._keys(np.asarray(terminal)[None]))
        self._window_new += agent.explored.add_key_rows(np.concatenate(keys))
        if self._window_steps >= self.log_every:
            self._close_window()
        return True

    def _close_window(self) -> None:
        if self._window_steps == 0:
            return
        agent = self.model
        agent.iteration += 1
        entry = {
            "iteration": agent.iteration,
            "timesteps": int(agent.num_timesteps // self.rows_per_team),
            "normalized_reward": self._window_reward / self._window_steps,
            "explored_states": len(agent.explored),
            "new_states": self._window_new,
            "simulator_steps": int(agent.simulator_steps),
            "iteration_time": time.perf_counter() - self._window_start,
        }
        agent.history.append(entry)
        log_iteration(self.bench_logger, {**entry, "iterations": entry["iteration"]}, entry["timesteps"])
        if self.verbose >= 1:
            print(f"iteration {entry['iteration']}: reward {entry['normalized_reward']:.3f}, explored "
                  f"{entry['explored_states']} (+{entry['new_states']}), {entry['iteration_time']:.2f}s")
        self._start_window()

    def _on_training_end(self) -> None:
        self._close_window()


# ---------------------------------------------------------------------------------------------- agents
class BenchAgentMixin:
    """What the three SB3 agents add to their SB3 class (see the module docstring).

    :param log_every: team steps per logged iteration (:class:`BenchMetricsCallback`).
    :param n_envs: parallel copies of the game to collect from.
    """

    #: extra constructor arguments (not SB3's)
    bench_params: ClassVar[tuple[str, ...]] = ("log_every", "n_envs", "absorbing_success")
    #: SB3 class the agent extends
    sb3_class: ClassVar[type]
    #: rows of the VecEnv per team step (n_agents for per-robot learners)
    rows_per_team_step: int = 1

    def __init__(self, policy: Any, env: Any, *, log_every: int = DEFAULT_LOG_EVERY, n_envs: int = 1,
                 absorbing_success: bool = True, **kwargs: Any) -> None:
        vec = self._bench_init(env, log_every, n_envs, absorbing_success)
        super().__init__(policy, vec, **kwargs)  # the SB3 class, next in the MRO
        self._attach_absorbing(self.env)
        # what load() needs to rebuild, in plain JSON, so that the file need not be unpickled
        self.bench_format = BENCH_FORMAT
        self.bench_policy = policy if isinstance(policy, str) else None
        signature = inspect.signature(self.sb3_class.__init__).parameters
        self.bench_schedules = {k: kwargs.get(k, signature[k].default) for k in _SCHEDULES if k in signature}

    def _bench_init(self, env: Any, log_every: int, n_envs: int, absorbing_success: bool = True) -> Any:
        self.absorbing_success = bool(absorbing_success)
        self.log_every = check_positive_int("log_every", log_every)
        self.bench_n_envs = check_positive_int("n_envs", n_envs)
        self.history: list[dict[str, float]] = []
        self.explored = ExploredStates()
        self.iteration = 0
        self.simulator_steps = 0
        self.game = None
        self.bench_env_id = env if isinstance(env, str) else getattr(getattr(env, "spec", None), "id", None)
        if env is None:
            return None
        vec = self.make_env(env, self.bench_n_envs)
        self._set_game(vec, env)
        return vec

    def _set_game(self, vec: Any, original: Any = None) -> None:
        game = find_game(vec)
        if game is None and original is not None:
            game = find_game(original)
        if game is None:
            raise ValueError(f"{type(self).__name__} needs a qcp game env (e.g. 'qcp/CoopNav-3-v0'), got {original!r}")
        self.game = game
        self.n_agents, self.n_actions, self.n_features = game.n_agents, game.n_actions, game.n_features
        self._attach_absorbing(vec)

    def _attach_absorbing(self, vec: Any) -> None:
        """Give the env's :class:`VecAbsorbingSuccess` this agent's switch and discount."""
        wrapper = _absorbing_wrapper(vec)
        if wrapper is not None:
            wrapper.enabled = bool(getattr(self, "absorbing_success", True))
            wrapper.gamma = float(getattr(self, "gamma", wrapper.gamma))

    @classmethod
    def make_env(cls, env: Any, n_envs: int = 1) -> VecEnv:  # pragma: no cover - per class
        raise NotImplementedError

    def _excluded_save_params(self) -> list[str]:
        return super()._excluded_save_params() + ["game", "explored"]  # type: ignore[misc]

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        """SB3's ``save`` (a zip SB3 reads too), with the explored states as plain JSON (hex keys)."""
        self.bench_explored = [row.tobytes().hex() for row in self.explored.key_array()]
        try:
            super().save(path, exclude=exclude, include=include)  # type: ignore[misc]
        finally:
            del self.bench_explored

    def set_env(self, env: Any, force_reset: bool = True) -> None:
        """Like SB3's, but ``env`` may be a team env or a game id (it is wrapped as by ``__init__``)."""
        vec = self.make_env(env, getattr(self, "n_envs", 1) if not isinstance(env, VecEnv) else 1)
        super().set_env(vec, force_reset)  # type: ignore[misc]
        self._set_game(vec, env)

    def learn(self: SelfAgent, total_timesteps: int, callback: MaybeCallback = None, log_interval: int = 1,
              tb_log_name: str | None = None, reset_num_timesteps: bool = True,
              progress_bar: bool = False) -> SelfAgent:
        """SB3's ``learn`` with :class:`BenchMetricsCallback` attached (after the given callbacks).
        ``total_timesteps`` counts team steps."""
        check_positive_int("total_timesteps", total_timesteps)
        if self.env is None or self.game is None:  # type: ignore[attr-defined]
            raise ValueError("this agent has no environment: pass env= to load() or call set_env() before learn()")
        given = [] if callback is None else list(callback) if isinstance(callback, list) else [callback]
        callbacks = [c if isinstance(c, BaseCallback) else ConvertCallback(c) for c in given]
        # first: a window that closes at a step is in the history before a checkpoint callback saves it
        callbacks.insert(0, BenchMetricsCallback(self.log_every, verbose=self.verbose))  # type: ignore[attr-defined]
        kwargs = dict(callback=callbacks, log_interval=log_interval, reset_num_timesteps=reset_num_timesteps,
                      progress_bar=progress_bar, tb_log_name=tb_log_name or self.default_tb_log_name)
        return super().learn(total_timesteps * self.rows_per_team_step, **kwargs)  # type: ignore[misc]

    #: TensorBoard run name when learn() gets none (SB3 names runs after the algorithm: DQN_1, PPO_1)
    default_tb_log_name: ClassVar[str]

    def predict_joint(self, observation: np.ndarray, deterministic: bool = True) -> np.ndarray:
        """Joint action(s) for the team env from team observation(s) (the feature vector),
        ``(n_agents,)`` for one observation, ``(B, n_agents)`` for ``(B, n_features)``."""
        obs = np.asarray(observation, dtype=np.float32)
        if obs.ndim not in (1, 2) or obs.shape[-1] != self.n_features:
            raise ValueError(f"team observation must have shape ({self.n_features},) or (B, {self.n_features}), "
                             f"got {obs.shape}")
        joint = self._joint_actions(obs.reshape(-1, self.n_features), deterministic)
        return joint[0] if obs.ndim == 1 else joint

    def _joint_actions(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        actions, _ = self.predict(obs, deterministic=deterministic)  # type: ignore[attr-defined]
        return np.asarray(actions, dtype=np.int64).reshape(len(obs), self.n_agents)

    @classmethod
    def load(cls, path: str | pathlib.Path | io.BufferedIOBase, env: Any = None, device: Any = "auto",
             custom_objects: dict | None = None, print_system_info: bool = False, force_reset: bool = True,
             n_envs: int = 1, **kwargs: Any):
        """SB3's ``load``, without unpickling: the zip's ``data`` is read as JSON first, its format
        tag checked, and every entry SB3 would unpickle is rebuilt from plain values instead (the
        spaces from the env, the policy class from its name, schedules from the values given at
        construction, episode buffers and the last observation reset); an entry it cannot rebuild
        is refused (ValueError naming it). ``env`` may be a team env or a game id (``n_envs``
        copies of it); default: the game the agent was saved with."""
        if model_file_missing(path):
            raise FileNotFoundError(errno.ENOENT, "no such model file", str(path))
        raw = _read_zip_data(path)
        name = getattr(path, "name", path)
        if raw.get("bench_format") != BENCH_FORMAT:
            raise ValueError(f"cannot load {name!r}: it has no qcp-bench learner format tag (found "
                             f"{raw.get('bench_format')!r}; this version reads {BENCH_FORMAT!r}), so it was not saved by "
                             "qcp-bench's SB3 agents of this version, and qcp-bench does not unpickle model files")
        if env is None:
            env = raw.get("bench_env_id")
            if not env:
                raise ValueError(f"cannot load {name!r} without env=: it records no game id")
        vec = cls.make_env(env, n_envs)
        rebuilt = cls._safe_objects(raw, vec, name)
        rebuilt.update(custom_objects or {})
        if hasattr(path, "seek"):
            path.seek(0)
        model = super().load(path, env=vec, device=device, custom_objects=rebuilt,  # type: ignore[misc]
                             print_system_info=print_system_info, force_reset=force_reset, **kwargs)
        model._set_game(model.env, env)
        model.explored = ExploredStates()
        model.explored.add(bytes.fromhex(k) for k in raw.get("bench_explored", []))
        model.__dict__.pop("bench_explored", None)
        return model

    @classmethod
    def _safe_objects(cls, raw: dict, vec: VecEnv, name: Any) -> dict[str, Any]:
        """A plain replacement for every serialized entry of ``raw`` (SB3's ``custom_objects``)."""
        policy = raw.get("bench_policy")
        aliases = getattr(cls, "policy_aliases", {})
        if policy not in aliases:
            raise ValueError(f"cannot load {name!r}: its policy {policy!r} is not one of {sorted(aliases)}")
        known = {"observation_space": vec.observation_space, "action_space": vec.action_space,
                 "policy_class": aliases[policy], **dict.fromkeys(_REBUILT_ON_LOAD),
                 **(raw.get("bench_schedules") or {})}
        out = {}
        for key, value in raw.items():
            if not (isinstance(value, dict) and ":serialized:" in value):
                continue
            if key == "policy_kwargs":
                out[key] = _plain_policy_kwargs(value, name)
            elif key in known:
                out[key] = known[key]
            else:
                raise ValueError(f"cannot load {name!r}: its entry {key!r} holds a pickled Python object, which "
                                 "qcp-bench does not unpickle (docs/reliability.md)")
        return out


def _read_zip_data(path: Any) -> dict:
    """The JSON of an SB3 zip's ``data`` entry, parsed as JSON only (nothing is unpickled)."""
    import json
    import zipfile

    name = getattr(path, "name", path)
    try:
        if hasattr(path, "read"):
            archive = zipfile.ZipFile(io.BytesIO(path.read()))
        else:
            target = pathlib.Path(path)
            archive = zipfile.ZipFile(target if target.is_file() else pathlib.Path(f"{target}.zip"))
        with archive:
            data = json.loads(archive.read("data").decode("utf-8"))
    except (zipfile.BadZipFile, KeyError, ValueError, UnicodeDecodeError, OSError) as exc:
        raise ValueError(f"cannot load {name!r}: not a readable qcp-bench learner file ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"cannot load {name!r}: its data is not a mapping")
    return data


def _plain_policy_kwargs(value: dict, name: Any) -> dict:
    """``policy_kwargs`` that SB3 pickled (it holds a class, e.g. ``activation_fn``) rebuilt from the
    readable copy SB3 writes beside the pickle: plain values, and torch.nn module classes by name."""
    import re

    import torch

    out = {}
    for key, item in value.items():
        if key.startswith(":"):
            continue
        match = re.fullmatch(r"<class 'torch\.nn\.modules\.[a-z_.]+\.([A-Za-z0-9_]+)'>", item) if isinstance(item, str) else None
        cls = getattr(torch.nn, match.group(1), None) if match else None
        if isinstance(cls, type) and issubclass(cls, torch.nn.Module):
            out[key] = cls
        elif match is None and not (isinstance(item, str) and item.startswith("<")):
            out[key] = item
        else:
            raise ValueError(f"cannot load {name!r}: policy_kwargs[{key!r}] is {item}, which qcp-bench will not unpickle")
    return out


class BenchDQN(BenchAgentMixin, DQN):
    """SB3 DQN over the flattened joint action ``Discrete(n_actions ** n_agents)``.

    ``predict`` returns flat indices (SB3's meaning on the agent's env); :meth:`predict_joint`
    returns joint actions for the team env. Arguments: those of :class:`stable_baselines3.DQN` and
    of :class:`BenchAgentMixin`.
    """

    sb3_class = DQN
    default_tb_log_name = "DQN"

    @classmethod
    def make_env(cls, env: Any, n_envs: int = 1) -> VecEnv:
        return make_team_vec_env(env, n_envs, flatten=True)

    def _setup_model(self) -> None:
        with warnings.catch_warnings():
            # after load() the n-step buffer SB3 chose is saved with its n_steps: SB3's warning is spurious
            kwargs = self.replay_buffer_kwargs or {}
            if self.replay_buffer_class is NStepReplayBuffer and kwargs.get("n_steps") == self.n_steps:
                warnings.filterwarnings("ignore", message=".*is ignored because a custom `replay_buffer_class`")
            super()._setup_model()

    def _joint_actions(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        flat, _ = self.predict(obs, deterministic=deterministic)
        nvec = (self.n_actions,) * self.n_agents
        return np.stack(np.unravel_index(np.asarray(flat, dtype=np.int64).reshape(-1), nvec), axis=1)


class BenchPPO(BenchAgentMixin, PPO):
    """SB3 PPO on the team env's ``MultiDiscrete`` joint action (a centralised controller).
    Arguments: those of :class:`stable_baselines3.PPO` and of :class:`BenchAgentMixin`."""

    sb3_class = PPO
    default_tb_log_name = "PPO"

    @classmethod
    def make_env(cls, env: Any, n_envs: int = 1) -> VecEnv:
        return make_team_vec_env(env, n_envs, flatten=False)


class SharedPPO(BenchAgentMixin, PPO):
    """Per-robot SB3 PPO with shared parameters on the game's PettingZoo parallel env (SuperSuit).

    The VecEnv has ``n_envs * n_agents`` rows, one per robot; a robot observes the team features
    and a one-hot of its index and gets the team reward. ``predict`` takes per-robot observations
    (SB3's meaning); :meth:`predict_joint` takes team observations. ``learn(total_timesteps)``
    counts team steps (SB3's ``num_timesteps`` inside counts ``n_agents`` per team step).

    SuperSuit's VecEnv has no ``seed()``, so :meth:`set_random_seed` seeds python/numpy/torch and the
    action space, and resets the parallel envs with ``seed + i`` (copy ``i``).
    """

    sb3_class = PPO
    default_tb_log_name = "SharedPPO"

    @property
    def rows_per_team_step(self) -> int:  # type: ignore[override]
        return self.n_agents

    @classmethod
    def make_env(cls, env: Any, n_envs: int = 1) -> VecEnv:
        return make_shared_vec_env(env, n_envs)

    def set_random_seed(self, seed: int | None = None) -> None:
        concat = _concat_env(self.env) if self.env is not None else None
        if seed is None:
            if concat is not None:  # the copies were cloned with one generator: tell them apart
                concat.reset(seed=int(np.random.SeedSequence().entropy % 2**31))
            return
        sb3_set_random_seed(seed, using_cuda=self.device.type == "cuda")
        self.action_space.seed(seed)
        if concat is not None:
            concat.reset(seed=int(seed))

    def set_env(self, env: Any, force_reset: bool = True) -> None:
        vec = self.make_env(env, self.n_envs // max(self.n_agents, 1)) if not isinstance(env, VecEnv) else env
        PPO.set_env(self, vec, force_reset)
        self._set_game(vec, env)

    def _joint_actions(self, obs: np.ndarray, deterministic: bool) -> np.ndarray:
        batch, n = len(obs), self.n_agents
        per_robot = np.zeros((batch, n, self.n_features + n), dtype=np.float32)
        per_robot[:, :, : self.n_features] = obs[:, None, :]
        per_robot[:, np.arange(n), self.n_features + np.arange(n)] = 1.0
        actions, _ = self.predict(per_robot.reshape(batch * n, -1), deterministic=deterministic)
        return np.asarray(actions, dtype=np.int64).reshape(batch, n)

    @classmethod
    def load(cls, path, env=None, device="auto", custom_objects=None, print_system_info=False, force_reset=True,
             n_envs: int = 1, **kwargs):
        """SB3's ``load``; ``env`` may be a game id, a team env or a qcp parallel env (``n_envs`` copies);
        the fresh parallel envs are seeded from the saved seed, as at construction."""
        return super().load(path, env=env, device=device, custom_objects=custom_objects,
                            print_system_info=print_system_info, force_reset=force_reset, n_envs=n_envs, **kwargs)


# ---------------------------------------------------------------------------------------------- factory
def check_overrides(name: str, cls: type[BenchAgentMixin], overrides: dict[str, Any], policy: Any = "MlpPolicy") -> None:
    """A ValueError naming the bad key (and the close matches) for an unknown hyperparameter or
    ``policy_kwargs`` entry, or an obviously invalid value, before SB3 sees it."""
    accepted = accepted_params(cls.sb3_class.__init__, ("policy", "env", "_init_setup_model"))
    accepted |= set(cls.bench_params)
    reject_unknown(overrides, accepted, f"hyperparameter {{key!r}} for {name!r}")
    policy_cls = cls.sb3_class.policy_aliases.get(policy, policy) if isinstance(policy, str) else policy
    policy_kwargs = overrides.get("policy_kwargs") or {}
    if not isinstance(policy_kwargs, dict):
        raise ValueError(f"policy_kwargs for {name!r} must be a dict, got {policy_kwargs!r}")
    if isinstance(policy_cls, type):
        allowed = accepted_params(policy_cls.__init__, ("observation_space", "action_space", "lr_schedule"))
        reject_unknown(policy_kwargs, allowed, f"policy_kwargs entry {{key!r}} for {name!r} ({policy_cls.__name__})")
    for key in ("gamma", "gae_lambda", "exploration_fraction", "exploration_initial_eps", "exploration_final_eps",
                "tau"):
        if key in overrides and not (isinstance(overrides[key], (int, float)) and 0 <= overrides[key] <= 1):
            raise ValueError(f"{key} for {name!r} must be a number in [0, 1], got {overrides[key]!r}")
    lr = overrides.get("learning_rate")
    if lr is not None and not callable(lr) and not (isinstance(lr, (int, float)) and lr > 0):
        raise ValueError(f"learning_rate for {name!r} must be a positive number or a schedule, got {lr!r}")
    for key in ("n_steps", "batch_size", "n_epochs", "buffer_size", "gradient_steps", "target_update_interval",
                "log_every", "n_envs"):
        if key in overrides:
            value = overrides[key]
            integer = isinstance(value, (int, np.integer)) and not isinstance(value, bool)
            if not integer or not (value >= 1 or (key == "gradient_steps" and value == -1)):
                raise ValueError(f"{key} for {name!r} must be a positive integer, got {value!r}")


def _builder(name: str, cls: type[BenchAgentMixin]) -> Callable[..., BenchAgentMixin]:
    def build(env, seed: int | None = None, tensorboard_log: str | None = None, policy: Any = "MlpPolicy",
              **overrides: Any):
        check_overrides(name, cls, overrides, policy)
        return cls(policy, env, seed=seed, tensorboard_log=tensorboard_log, **overrides)

    build.__doc__ = (f"Build {cls.__name__} on ``env`` (a qcp team env or its id); keyword arguments go to "
                     f"{cls.sb3_class.__name__} (and ``log_every``, ``n_envs``).")
    build.__name__ = build.__qualname__ = f"build_{name.replace('-', '_')}"
    return build


#: the registered defaults (tuned on CoopNav-3 and DoorPassing, see docs/baselines.md)
DQN_DEFAULTS: dict[str, Any] = dict(
    learning_rate=1e-3, buffer_size=50_000, learning_starts=1_000, batch_size=128, gamma=0.9, n_steps=3,
    train_freq=4, gradient_steps=1, target_update_interval=500, exploration_fraction=0.1,
    exploration_final_eps=0.05, policy_kwargs=dict(net_arch=[256, 256]),
)
PPO_DEFAULTS: dict[str, Any] = dict(
    n_envs=8, n_steps=128, batch_size=256, n_epochs=10, learning_rate=1e-3, gamma=0.9, gae_lambda=0.95,
    ent_coef=0.01, policy_kwargs=dict(net_arch=[128, 128]),
)
SHARED_PPO_DEFAULTS: dict[str, Any] = dict(PPO_DEFAULTS)

build_dqn = _builder("dqn", BenchDQN)
build_ppo = _builder("ppo", BenchPPO)
build_ppo_shared = _builder("ppo-shared", SharedPPO)

register("dqn", build_dqn, BenchDQN, "SB3 DQN on the team env, joint action flattened to Discrete", **DQN_DEFAULTS)
register("ppo", build_ppo, BenchPPO, "SB3 PPO on the team env's MultiDiscrete joint action", **PPO_DEFAULTS)
register("ppo-shared", build_ppo_shared, SharedPPO,
         "SB3 PPO per robot with shared parameters on the PettingZoo parallel env (SuperSuit)", **SHARED_PPO_DEFAULTS)

__all__ = ["BenchDQN", "BenchPPO", "SharedPPO", "BenchMetricsCallback", "BenchAgentMixin", "DEFAULT_LOG_EVERY",
           "SB3VecEnv", "make_team_vec_env", "make_shared_vec_env", "find_game", "check_overrides", "build_dqn",
           "build_ppo", "build_ppo_shared"]
