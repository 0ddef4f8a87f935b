"""The VecEnvs the SB3 learners train on, and :func:`find_game`, which finds the game under any of
them.

* :func:`make_team_vec_env`: copies of the Gymnasium team env in a ``DummyVecEnv`` (the joint
  action flattened for DQN), each in a ``Monitor``;
* :func:`make_shared_vec_env`: the game's PettingZoo parallel env as a SuperSuit VecEnv with one
  row per robot (per-robot PPO), truncations told apart from terminations;
* :class:`VecAbsorbingSuccess`: success as an absorbing state, as the planners value it;
* :class:`SB3VecEnv`: a Gymnasium ``VectorEnv`` (e.g. a game's batched vector env) as an SB3
  ``VecEnv``.
"""

from __future__ import annotations

import copy
import warnings
from typing import Any, Callable, Iterator

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper, VecMonitor

import qcp_envs
from qcp_envs.checks import check_positive_int
from qcp_envs.core import Scenario
from qcp_envs.parallel_env import CooperativeParallelEnv
from qcp_envs.team_env import FlattenJointAction, TeamEnv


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
        return qcp_envs.make_team_env(env)  # any registered qcp game, built-in or not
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
        qcp_envs.make_team_env(env)  # validate once, clearly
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

        venv = SB3VecEnv(gym.make_vec("qcp/DoorPassing-v1", num_envs=8, vectorization_mode="vector_entry_point",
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


def _stack(venv: Any) -> Iterator[Any]:
    """``venv`` and every VecEnv it wraps, outermost first."""
    while venv is not None:
        yield venv
        venv = getattr(venv, "venv", None)


def absorbing_wrapper(venv: Any) -> VecAbsorbingSuccess | None:
    """The :class:`VecAbsorbingSuccess` in ``venv``'s stack (None if there is none)."""
    return next((v for v in _stack(venv) if isinstance(v, VecAbsorbingSuccess)), None)


def concat_vec_env(venv: Any) -> Any:
    """SuperSuit's ConcatVecEnv in ``venv``'s stack (what can be reset with a seed), or None."""
    return next((v for v in _stack(venv) if hasattr(v, "vec_envs")), None)


__all__ = ["make_team_vec_env", "make_shared_vec_env", "VecAbsorbingSuccess", "SB3VecEnv", "find_game"]
