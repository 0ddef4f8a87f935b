"""What turns an SB3 algorithm into a benchmark agent: :class:`BenchAgentMixin`, the base of the
three learners of :mod:`baselines.sb3`, with the pickle-free ``load`` of their files.

The agent *is* the SB3 model (a thin subclass): ``learn``, ``predict``, ``save``, ``Cls.load(path,
env=...)``, callbacks and ``evaluate_policy`` work as in SB3. What the mixin adds:

* the env may be a qcp team env or its gym id (``"qcp/CoopNav-3-v0"``); the right wrapping
  (flattening, vectorising, the PettingZoo conversion: :mod:`baselines.vec_envs`) is done by
  ``__init__``, ``set_env`` and ``load``;
* :class:`~baselines.callbacks.BenchMetricsCallback` is attached by ``learn``: every ``log_every``
  team steps (one "iteration" of a learner) it writes the benchmark's shared TensorBoard tags
  (:data:`qcp_agents.metrics.TAGS`) and appends a dict with the planners' keys to ``agent.history``;
* :meth:`~BenchAgentMixin.predict_joint` maps team observations to joint actions of the team env,
  for every agent the same way (``predict`` keeps SB3's meaning: actions of the agent's own env);
* for every algorithm of the benchmark a "timestep" is one team step: a per-robot learner's
  ``learn`` counts team steps, although SB3 inside it counts one transition per robot;
* ``save`` writes SB3's zip plus plain-JSON entries, and ``load`` reads it without unpickling.
"""

from __future__ import annotations

import errno
import inspect
import io
import math
import os
import pathlib
import pickle  # noqa: S403 - for its error class only: nothing is unpickled
import re
import struct
import zipfile
import zlib
from typing import Any, ClassVar, TypeVar

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, ConvertCallback
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.vec_env import VecEnv

from baselines.callbacks import DEFAULT_LOG_EVERY, BenchMetricsCallback
from baselines.registry import check_hyperparameter_names
from baselines.vec_envs import absorbing_wrapper, find_game
from qcp_agents.planner import MAX_SAVED_COUNTER
from qcp_agents.serialization import (MAX_JSON_BYTES, ModelFileError, excerpt, open_zip, parse_json,
                                      read_member)
from qcp_envs.checks import accepted_params, check_positive_float, check_positive_int, check_probability
from qcp_envs.metrics import DistinctStates
from qcp_envs.registration import check_file_env_id
from qcp_envs.versions import check_saved_fingerprint, model_digest

_HEX = re.compile(r"(?:[0-9a-f]{2})*")

SelfAgent = TypeVar("SelfAgent", bound="BenchAgentMixin")

#: the format tag of a learner's model file (SB3's zip, read without unpickling: :meth:`BenchAgentMixin.load`):
#: 2 has the metrics of issue 36 (qcp_envs.metrics); 1 loads with its history renamed (its counts
#: were already today's distinct states and transitions; CPU seconds were not counted)
BENCH_FORMAT = "qcp-bench/sb3-learner/2"
BENCH_FORMAT_V1 = "qcp-bench/sb3-learner/1"
#: format 1's history keys -> today's (qcp_envs.metrics)
_RENAMED_METRICS_V1 = {"explored_states": "distinct_states", "new_states": "new_distinct_states",
                       "simulator_steps": "simulator_transitions"}
#: serialized entries of an SB3 zip that are rebuilt (or reset) on load instead of unpickled
_REBUILT_ON_LOAD = ("_last_obs", "_last_episode_starts", "_last_original_obs", "ep_info_buffer",
                    "ep_success_buffer", "lr_schedule", "exploration_schedule", "replay_buffer_class",
                    "rollout_buffer_class", "action_noise")
#: serialized entries that SB3 converts from a plain value at set-up: that value is kept at construction
_SCHEDULES = ("train_freq", "clip_range", "clip_range_vf")


def model_file_missing(path: Any) -> bool:
    """True when ``path`` (a str or path-like) names no file, with or without the ``.zip`` suffix SB3
    adds (whose error would name ``path.zip``, a file the user never mentioned)."""
    if not isinstance(path, (str, os.PathLike)):
        return False
    return not (os.path.isfile(path) or os.path.isfile(f"{os.fspath(path)}.zip"))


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
        self.distinct = DistinctStates()
        self.iteration = 0
        self.simulator_transitions = 0
        self.cpu_seconds = 0.0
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
        wrapper = absorbing_wrapper(vec)
        if wrapper is not None:
            wrapper.enabled = bool(getattr(self, "absorbing_success", True))
            wrapper.gamma = float(getattr(self, "gamma", wrapper.gamma))

    @classmethod
    def make_env(cls, env: Any, n_envs: int = 1) -> VecEnv:  # pragma: no cover - per class
        raise NotImplementedError

    def _excluded_save_params(self) -> list[str]:
        return super()._excluded_save_params() + ["game", "distinct"]  # type: ignore[misc]

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        """SB3's ``save`` (a zip SB3 reads too), with the distinct states as plain JSON (hex keys) and
        the game's fingerprint (:func:`~qcp_envs.versions.model_digest`)."""
        self.bench_distinct_states = [row.tobytes().hex() for row in self.distinct.key_array()]
        # what a load by the file's own id checks (a game changed under its id is refused)
        self.bench_game_fingerprint = model_digest(self.game) if self.game is not None else None
        try:
            super().save(path, exclude=exclude, include=include)  # type: ignore[misc]
        finally:
            del self.bench_distinct_states, self.bench_game_fingerprint

    def set_env(self, env: Any, force_reset: bool = True) -> None:
        """Like SB3's, but ``env`` may be a team env or a game id (it is wrapped as by ``__init__``)."""
        vec = self.make_env(env, getattr(self, "n_envs", 1) if not isinstance(env, VecEnv) else 1)
        super().set_env(vec, force_reset)  # type: ignore[misc]
        self._set_game(vec, env)

    def learn(self: SelfAgent, total_timesteps: int, callback: MaybeCallback = None, log_interval: int = 1,
              tb_log_name: str | None = None, reset_num_timesteps: bool = True,
              progress_bar: bool = False) -> SelfAgent:
        """SB3's ``learn`` with :class:`BenchMetricsCallback` attached (before the given callbacks).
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
        if raw.get("bench_format") not in (BENCH_FORMAT, BENCH_FORMAT_V1):
            raise ModelFileError(f"cannot load {name!r}: it has no qcp-bench learner format tag (found "
                                 f"{excerpt(raw.get('bench_format'))}; this version reads {BENCH_FORMAT!r} and "
                                 f"{BENCH_FORMAT_V1!r}), so it was not saved by qcp-bench's SB3 agents, and qcp-bench "
                                 "does not unpickle model files")
        cls._check_saved_settings(raw, name)
        from_file = env is None  # the caller's env= is their choice: only a game made from the file's id is compared
        if env is None:
            env = raw.get("bench_env_id")
            if not env:
                raise ModelFileError(f"cannot load {name!r} without env=: it records no game id")
            try:  # an id from a file: registered, never a module to import
                env = check_file_env_id(env, f"cannot load {name!r} without env=",
                                        remedy="retrain, or pass env= knowingly")
            except ValueError as exc:
                raise ModelFileError(str(exc)) from None
        vec = cls.make_env(env, n_envs)
        try:  # files saved before 0.2.0 have none
            check_saved_fingerprint(raw.get("bench_game_fingerprint"), find_game(vec) if from_file else None,
                                    f"cannot load {name!r}", raw.get("bench_env_id"))
        except ValueError as exc:
            raise ModelFileError(str(exc)) from None
        rebuilt = cls._safe_objects(raw, vec, name)
        rebuilt.update(custom_objects or {})
        if hasattr(path, "seek"):
            path.seek(0)
        try:
            model = super().load(path, env=vec, device=device, custom_objects=rebuilt,  # type: ignore[misc]
                                 print_system_info=print_system_info, force_reset=force_reset, **kwargs)
        except (KeyError, TypeError, ValueError, AttributeError, IndexError, OverflowError, RuntimeError, EOFError,
                pickle.UnpicklingError, struct.error, zipfile.BadZipFile, zlib.error) as exc:  # torch's weights-only reads too
            raise ModelFileError(f"cannot load {name!r}: its contents are not a {cls.__name__} "
                                 f"({type(exc).__name__}: {excerpt(str(exc), 200)})") from None
        if "tensorboard_log" not in kwargs:  # where learn() writes is the caller's choice, never the file's
            model.tensorboard_log = None
        model._set_game(model.env, env)
        model.distinct = DistinctStates()
        if raw.get("bench_format") == BENCH_FORMAT_V1:
            model.distinct.add(bytes.fromhex(k) for k in raw.get("bench_explored", []))
            model.__dict__.pop("bench_explored", None)
            model.simulator_transitions = model.__dict__.pop("simulator_steps", 0)
            model.cpu_seconds = math.nan
            model.history = [{**{_RENAMED_METRICS_V1.get(k, k): v for k, v in entry.items()}, "cpu_seconds": math.nan}
                             for entry in model.history]
            model.bench_format = BENCH_FORMAT
        else:
            model.distinct.add(bytes.fromhex(k) for k in raw.get("bench_distinct_states", []))
        model.__dict__.pop("bench_distinct_states", None)
        model.__dict__.pop("bench_game_fingerprint", None)
        return model

    #: the counters a saved learner holds (whole numbers >= 0)
    _COUNTERS: ClassVar[tuple[str, ...]] = ("num_timesteps", "_total_timesteps", "_num_timesteps_at_start",
                                            "_episode_num", "_n_updates", "_n_calls", "iteration", "simulator_steps",
                                            "simulator_transitions")

    @classmethod
    def _check_saved_settings(cls, raw: dict, name: Any) -> None:
        """The file's settings through the factory's own checks (:func:`check_overrides`:
        ranges, types) and its counters as whole numbers, before SB3 builds anything from them; a
        ModelFileError naming the file and the setting."""
        accepted = accepted_params(cls.sb3_class.__init__, ("policy", "env", "_init_setup_model")) | set(cls.bench_params)
        plain = {k: v for k, v in raw.items() if k in accepted and k != "policy_kwargs"
                 and not (isinstance(v, dict) and ":serialized:" in v)}
        try:
            check_overrides(cls.__name__, cls, plain)
            for key in cls._COUNTERS:
                if key in raw and check_positive_int(key, raw[key], 0) > MAX_SAVED_COUNTER:
                    raise ValueError(f"{key} must be at most {MAX_SAVED_COUNTER:,} (a 64-bit count), got "
                                     f"{excerpt(raw[key])}")
            history = raw.get("history", [])
            if not isinstance(history, list) or not all(isinstance(h, dict) for h in history):
                raise ValueError("its history is not a list of mappings")
            for key in ("bench_distinct_states", "bench_explored"):  # format 2's, format 1's
                keys = raw.get(key, [])
                if not isinstance(keys, list) or not all(isinstance(k, str) and _HEX.fullmatch(k) for k in keys):
                    raise ValueError(f"its {key} is not a list of hex keys")
        except ValueError as exc:
            raise ModelFileError(f"cannot load {name!r}: a saved setting is refused: {excerpt(str(exc), 200)}") from None

    @classmethod
    def _safe_objects(cls, raw: dict, vec: VecEnv, name: Any) -> dict[str, Any]:
        """A plain replacement for every serialized entry of ``raw`` (SB3's ``custom_objects``)."""
        policy = raw.get("bench_policy")
        aliases = getattr(cls, "policy_aliases", {})
        if not isinstance(policy, str) or policy not in aliases:
            raise ModelFileError(f"cannot load {name!r}: its policy {excerpt(policy)} is not one of {sorted(aliases)}")
        known = {"observation_space": vec.observation_space, "action_space": vec.action_space,
                 "policy_class": aliases[policy], **dict.fromkeys(_REBUILT_ON_LOAD),
                 **_mapping(raw.get("bench_schedules"), "bench_schedules", name)}
        out = {}
        for key, value in raw.items():
            if not (isinstance(value, dict) and ":serialized:" in value):
                continue
            if key == "policy_kwargs":
                out[key] = _plain_policy_kwargs(value, name)
            elif key in known:
                out[key] = known[key]
            else:
                raise ModelFileError(f"cannot load {name!r}: its entry {excerpt(key)} holds a pickled Python object, which "
                                 "qcp-bench does not unpickle (docs/reliability.md)")
        return out


def _read_zip_data(path: Any) -> dict:
    """The JSON of an SB3 zip's ``data`` entry, parsed as JSON only (nothing is unpickled), within
    the bounds of :mod:`qcp_agents.serialization` (the zip's and its members' sizes, the JSON's
    size and depth), which also bound what SB3 reads from it next."""
    name = getattr(path, "name", path)
    if hasattr(path, "read"):
        source = path
    else:
        target = pathlib.Path(path)
        source = target if target.is_file() else pathlib.Path(f"{target}.zip")
    with open_zip(source, name, "learner") as archive:
        if "data" not in archive.namelist():
            raise ModelFileError(f"cannot load {name!r}: no 'data' in it, so not a readable qcp-bench learner file")
        data = parse_json(read_member(archive, "data", name, MAX_JSON_BYTES), name, "data")
    if not isinstance(data, dict):
        raise ModelFileError(f"cannot load {name!r}: its data is not a mapping")
    return data


def _mapping(value: Any, key: str, name: Any) -> dict:
    """A saved entry that must be a mapping of plain names (empty when absent)."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ModelFileError(f"cannot load {name!r}: its {key} is {excerpt(value)}, not a mapping")
    return value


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
            raise ModelFileError(f"cannot load {name!r}: policy_kwargs[{excerpt(key)}] is {excerpt(item)}, which qcp-bench "
                                 "will not unpickle")
    return out


def check_overrides(name: str, cls: type[BenchAgentMixin], overrides: dict[str, Any], policy: Any = "MlpPolicy") -> None:
    """A ValueError naming the bad key (and the close matches) for an unknown hyperparameter or
    ``policy_kwargs`` entry, or an obviously invalid value, before SB3 sees it."""
    accepted = accepted_params(cls.sb3_class.__init__, ("policy", "env", "_init_setup_model"))
    accepted |= set(cls.bench_params)
    policy_cls = cls.sb3_class.policy_aliases.get(policy, policy) if isinstance(policy, str) else policy
    options = None
    if isinstance(policy_cls, type):
        options = accepted_params(policy_cls.__init__, ("observation_space", "action_space", "lr_schedule"))
    check_hyperparameter_names(name, overrides, accepted, options, getattr(policy_cls, "__name__", ""))
    for key in ("gamma", "gae_lambda", "exploration_fraction", "exploration_initial_eps", "exploration_final_eps",
                "tau"):
        if key in overrides:
            check_probability(f"{key} for {name!r}", overrides[key])
    lr = overrides.get("learning_rate")
    if lr is not None and not callable(lr):  # a schedule is SB3's to call
        check_positive_float(f"learning_rate for {name!r}", lr)
    for key in ("n_steps", "batch_size", "n_epochs", "buffer_size", "gradient_steps", "target_update_interval",
                "log_every", "n_envs"):
        value = overrides.get(key)
        if key in overrides and not (key == "gradient_steps" and isinstance(value, (int, np.integer)) and value == -1):
            check_positive_int(f"{key} for {name!r}", value)  # gradient_steps=-1: as many as the env steps


__all__ = ["BenchAgentMixin", "BENCH_FORMAT", "check_overrides"]
