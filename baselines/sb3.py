"""The model-free comparators: Stable-Baselines3 DQN and PPO on the qcp games, logging the same
metrics as the planners, and their entries in the factory (:func:`baselines.make_agent`):

* ``"dqn"`` -- :class:`BenchDQN`, SB3 DQN on the Gymnasium team env with the joint action flattened
  to one ``Discrete(n_actions ** n_agents)`` action (:class:`~qcp_envs.team_env.FlattenJointAction`);
* ``"ppo"`` -- :class:`BenchPPO`, SB3 PPO on the team env's ``MultiDiscrete`` joint action (one
  categorical head per robot, one shared torso: a centralised controller);
* ``"ppo-shared"`` -- :class:`SharedPPO`, per-robot PPO with parameter sharing: the PettingZoo
  parallel env of the same game is turned into a vector env whose rows are the robots
  (SuperSuit), every robot sees the team features plus a one-hot of its index and one network acts
  for all of them (decentralised execution).

What the three add to their SB3 class is :class:`~baselines.bench_agent.BenchAgentMixin`; the
VecEnvs they train on are :mod:`baselines.vec_envs`, their metrics callback
:mod:`baselines.callbacks`. See ``docs/baselines.md`` for the design and the tuned hyperparameters.
"""

from __future__ import annotations

import warnings
from typing import Any, Callable

import numpy as np
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.buffers import NStepReplayBuffer
from stable_baselines3.common.utils import set_random_seed as sb3_set_random_seed
from stable_baselines3.common.vec_env import VecEnv

from baselines.bench_agent import BenchAgentMixin, check_overrides  # noqa: F401  (importable here, as before)
from baselines.callbacks import DEFAULT_LOG_EVERY, BenchMetricsCallback  # noqa: F401  (importable here, as before)
from baselines.registry import register
from baselines.vec_envs import SB3VecEnv, find_game  # noqa: F401  (importable here, as before)
from baselines.vec_envs import concat_vec_env, make_shared_vec_env, make_team_vec_env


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
        concat = concat_vec_env(self.env)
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
