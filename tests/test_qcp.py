"""Q-CP as an SB3-style agent: the usage of the issue, logging read back from real TensorBoard
event files, SB3 callbacks and evaluation, save/load, determinism and resume."""

from __future__ import annotations

import json
import zipfile

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import DQN
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import qcp_envs  # noqa: F401  (registers the games)
from baselines import VanillaUCT
from qcp_agents import QCP
from qcp_envs.metrics import PLANNER_KEYS, REWARD_CURVES, SHARED_KEYS, TAGS, curve_step
from qcp_agents.serialization import ARRAYS, DOCUMENT, ModelFileError

SMALL = dict(policy_steps=3, n_simulations=6, rollout={"length": 3})


def small_qcp(env_id="qcp/CoopNav-3-v0", seed=0, **kwargs):
    return QCP("GMMPolicy", gym.make(env_id), seed=seed, **{**SMALL, **kwargs})


def test_usage_of_the_issue(tmp_path):
    env = gym.make("qcp/CoopNav-3-v0")
    model = QCP("GMMPolicy", env, seed=0, tensorboard_log=str(tmp_path / "runs"), **SMALL)
    model.learn(total_timesteps=6, progress_bar=True)
    assert model.num_timesteps == 6 and model.iteration == 2
    obs, _ = env.reset(seed=1)
    action, state = model.predict(obs, deterministic=True)
    assert action.shape == (3,) and state is None and env.action_space.contains(action)
    model.save(tmp_path / "qcp_coopnav")
    loaded = QCP.load(tmp_path / "qcp_coopnav", env=env)
    batch = np.stack([env.reset(seed=s)[0] for s in range(20)])
    assert np.array_equal(loaded.predict(batch, deterministic=True)[0], model.predict(batch, deterministic=True)[0])
    for j in range(3):
        a, b = model.policy.q_values(j, batch.astype(float)), loaded.policy.q_values(j, batch.astype(float))
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert len(loaded.datasets[0]) == len(model.datasets[0]) > 0
    loaded.learn(3, reset_num_timesteps=False)
    assert loaded.iteration == 3


def test_tensorboard_has_the_shared_tags(tmp_path):
    model = small_qcp(tensorboard_log=str(tmp_path))
    model.learn(9, tb_log_name="qcp")
    runs = list(tmp_path.glob("qcp_*"))
    assert len(runs) == 1
    acc = EventAccumulator(str(runs[0]))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert set(TAGS.values()) | set(REWARD_CURVES.values()) <= tags
    for metric in ("expanded_states", "distinct_states", "simulator_transitions"):
        counts = acc.Scalars(TAGS[metric])
        assert len(counts) == 3
        assert [e.value for e in counts] == [h[metric] for h in model.history]
        assert all(b.value >= a.value for a, b in zip(counts, counts[1:]))
    for metric, tag in REWARD_CURVES.items():
        curve = acc.Scalars(tag)
        assert [c.step for c in curve] == [curve_step(metric, h[metric]) for h in model.history]
    rewards = [e.value for e in acc.Scalars(TAGS["normalized_reward"])]
    assert np.allclose(rewards, [h["normalized_reward"] for h in model.history], atol=1e-6)
    assert all(0 <= r <= 1 for r in rewards)


def test_sb3_callbacks_and_evaluate_policy(tmp_path):
    model = small_qcp()
    eval_env = gym.make("qcp/CoopNav-3-v0", max_cycles=10)
    eval_cb = EvalCallback(eval_env, eval_freq=3, n_eval_episodes=2, log_path=str(tmp_path / "eval"), verbose=0)
    ckpt_cb = CheckpointCallback(save_freq=3, save_path=str(tmp_path / "ckpt"), name_prefix="qcp")
    model.learn(6, callback=[eval_cb, ckpt_cb])
    assert eval_cb.n_calls == 6 and len(np.load(tmp_path / "eval" / "evaluations.npz")["results"]) == 2
    checkpoints = sorted((tmp_path / "ckpt").glob("qcp_*.zip"))
    assert len(checkpoints) == 2
    QCP.load(checkpoints[-1], env=gym.make("qcp/CoopNav-3-v0"))
    mean, std = evaluate_policy(model, eval_env, n_eval_episodes=3, deterministic=True)
    assert 0 <= mean <= 10 and std >= 0


def test_callback_can_stop_learning():
    from stable_baselines3.common.callbacks import StopTrainingOnMaxEpisodes

    model = small_qcp(env_id="qcp/CoopNav-3-v0", policy_steps=50)
    env_steps_cap = StopTrainingOnMaxEpisodes(max_episodes=1)
    model.env.envs[0].unwrapped.max_cycles = 4
    model.learn(100, callback=env_steps_cap)
    assert model.num_timesteps == 4 and model.iteration == 1


def test_same_seed_same_agent_and_different_seed_differs():
    a, b, c = small_qcp(seed=3), small_qcp(seed=3), small_qcp(seed=4)
    for m in (a, b, c):
        m.learn(6)
    assert np.array_equal(a.datasets[1].features, b.datasets[1].features)
    assert np.array_equal(a.datasets[1].targets, b.datasets[1].targets)
    probe = a.datasets[0].features
    assert np.array_equal(a.policy.q_values(0, probe)[0], b.policy.q_values(0, probe)[0])
    assert a.history[-1]["expanded_states"] == b.history[-1]["expanded_states"]
    assert a.history[-1]["distinct_states"] == b.history[-1]["distinct_states"]
    assert set(SHARED_KEYS) | set(PLANNER_KEYS) <= set(a.history[-1])  # the learners write the shared ones too
    assert not np.array_equal(a.datasets[1].features, c.datasets[1].features)


def test_resume_from_checkpoint_equals_uninterrupted(tmp_path):
    straight = small_qcp(seed=5)
    straight.learn(9)
    first = small_qcp(seed=5)
    first.learn(6)
    first.save(tmp_path / "half")
    resumed = QCP.load(tmp_path / "half", env=gym.make("qcp/CoopNav-3-v0"))
    resumed.learn(3, reset_num_timesteps=False)
    assert resumed.iteration == straight.iteration == 3
    probe = straight.datasets[2].features
    for j in range(3):
        assert np.array_equal(resumed.policy.q_values(j, probe)[0], straight.policy.q_values(j, probe)[0])
    assert resumed.history[-1]["expanded_states"] == straight.history[-1]["expanded_states"]
    assert resumed.history[-1]["distinct_states"] == straight.history[-1]["distinct_states"]


def test_mlp_policy_runs_through_the_same_loop():
    model = QCP("MlpPolicy", gym.make("qcp/DoorPassing-v1"), seed=0, policy_kwargs=dict(epochs=20), **SMALL)
    model.learn(6)
    assert model.policy.q_functions[0].is_fitted
    obs = np.zeros((4, 8), dtype=np.float32)
    assert model.predict(obs, deterministic=True)[0].shape == (4, 2)


def test_bad_arguments_are_named(tmp_path):
    env = gym.make("qcp/CoopNav-3-v0")
    with pytest.raises(ValueError, match="unknown policy 'CnnPolicy'"):
        QCP("CnnPolicy", env)
    with pytest.raises(ValueError, match="eps_admissible"):
        QCP("GMMPolicy", env, eps_admissible=2.0)
    with pytest.raises(ValueError, match="horizon"):
        QCP("GMMPolicy", env, horizon=0)
    with pytest.raises(ValueError, match="qcp_envs team env"):
        QCP("GMMPolicy", gym.make("CartPole-v1").unwrapped.__class__ and _multi_discrete_env())
    model = QCP("GMMPolicy", env, **SMALL)
    with pytest.raises(ValueError, match="shape"):
        model.predict(np.zeros(5))
    with pytest.raises(ValueError, match="total_timesteps"):
        model.learn(0)


def _multi_discrete_env():
    class Other(gym.Env):
        observation_space = gym.spaces.Box(-1, 1, (12,))
        action_space = gym.spaces.MultiDiscrete([5, 5, 5])

        def reset(self, *, seed=None, options=None):
            return np.zeros(12, dtype=np.float32), {}

        def step(self, action):
            return np.zeros(12, dtype=np.float32), 0.0, False, False, {}

    return Other()


def test_corrupted_or_foreign_files_are_refused_by_name(tmp_path):
    env = gym.make("qcp/CoopNav-3-v0")
    model = small_qcp()
    model.save(tmp_path / "good.zip")
    truncated = tmp_path / "truncated.zip"
    truncated.write_bytes((tmp_path / "good.zip").read_bytes()[:300])
    with pytest.raises(ValueError, match="truncated.zip"):
        QCP.load(truncated, env=env)
    garbage = tmp_path / "garbage.zip"
    garbage.write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match="garbage.zip"):
        QCP.load(garbage, env=env)
    foreign = tmp_path / "dqn.zip"
    DQN("MlpPolicy", "CartPole-v1", learning_starts=0, buffer_size=100).save(foreign)
    with pytest.raises(ValueError, match="dqn.zip.*Stable-Baselines3-style zip.*no longer unpickles"):
        QCP.load(foreign, env=env)
    vanilla = tmp_path / "vanilla.zip"  # another planner's file is not a QCP
    VanillaUCT("GMMPolicy", env, seed=0, policy_steps=2, n_simulations=3, rollout={"length": 2}).save(vanilla)
    with pytest.raises(ValueError, match="vanilla.zip.*as a QCP: it holds a 'VanillaUCT'"):
        QCP.load(vanilla, env=env)
    assert zipfile.is_zipfile(tmp_path / "good.zip")

def test_a_missing_file_is_named_as_given(tmp_path):
    import baselines

    env = gym.make("qcp/CoopNav-3-v0")
    for given in (tmp_path / "missing.zip", str(tmp_path / "missing")):  # SB3 would try and name 'missing.zip.zip'
        with pytest.raises(ValueError) as planner_error:
            QCP.load(given, env=env)
        with pytest.raises(FileNotFoundError) as learner_error:
            baselines.load_agent("dqn", given, env)
        for exc in (planner_error.value, learner_error.value):
            assert repr(str(given)) in str(exc) and f"{given}.zip" not in str(exc), str(exc)


def test_refit_after_every_search_as_alg_1_is_written():
    model = small_qcp(learning={"refit": "search"})
    fits = []
    original = model.policy.fit_inputs  # the planner's refit: its dataset's inputs as coded rows
    model.policy.fit_inputs = lambda jobs: (fits.extend(job[0] for job in jobs), original(jobs))
    model.learn(3)
    assert fits == [0, 1, 2] * 3  # T x n searches, one refit each
    assert model.history[-1]["refit_time"] > 0
    with pytest.raises(ValueError, match="refit"):
        small_qcp(learning={"refit": "never"})


def test_refit_after_every_team_step():
    model = small_qcp(learning={"refit": "step"})
    fits, lockstep = [], []
    original_fit, original_team = model.policy.fit_inputs, model._search.run_team
    model.policy.fit_inputs = lambda jobs: (fits.append(sorted(job[0] for job in jobs)), original_fit(jobs))
    model._search.run_team = lambda *args: (lockstep.append(1), original_team(*args))[1]
    model.learn(3)
    assert fits == [[0, 1, 2]] * 3  # one refit of every agent after each of the T team steps
    assert len(lockstep) == 3  # the agents' searches of a step still run together
    assert len(model.datasets[0]) > 0 and model.history[-1]["refit_time"] > 0


def test_plan_acts_with_the_searches():
    from qcp_envs import coop_nav_3_v0

    env = coop_nav_3_v0.team_env(n_agents=2, grid_size=4, slip_prob=0.0)
    model = QCP("GMMPolicy", env, seed=0, n_simulations=60, rollout={"length": 2}, epsilon=0.0)
    # robot 0 one step left of its target, robot 1 one step below its target
    joint = model.plan(np.array([0, 0, 1, 0, 3, 2, 3, 3], dtype=float), rng=np.random.default_rng(0))
    assert list(joint) == [3, 1]  # right, up
    env.reset(seed=0)
    assert env.action_space.contains(model.plan(env.state))
    with pytest.raises(ValueError, match="raw model state of shape \\(8,\\)"):
        model.plan(np.zeros(5))


def test_prune_from_success_searches_like_vanilla_uct_until_the_data_holds_a_success():
    """admission.prune_from="success": while no robot's data holds a sample whose successor ends
    the task, Q-CP's team steps are vanilla-UCT's (same seed: the same expanded states and Q-hat);
    once one does, Q-CP's own rule prunes again."""
    settings = dict(policy_steps=3, n_simulations=6, rollout={"length": 3}, policy_kwargs={"max_steps": 30, "min_steps": 10})
    env_id = "qcp/DoorPassing-v1"
    gated = QCP("MlpPolicy", gym.make(env_id), seed=4, admission={"prune_from": "success"}, **settings)
    vanilla = VanillaUCT("MlpPolicy", gym.make(env_id), seed=4, **settings)
    for agent in (gated, vanilla):
        agent.learn(3)
    # the last search starts 2 steps from a start and its tree is 4 deep: 6 steps; the door's shortest
    # crossing takes 9 (its exact optimum, no slips), so no sample can end the task
    assert not any(d.next_terminal.any() for d in gated.datasets)
    assert [h["new_expanded_states"] for h in gated.history] == [h["new_expanded_states"] for h in vanilla.history]
    np.testing.assert_array_equal(gated.datasets[1].targets, vanilla.datasets[1].targets)
    assert gated._active_search().rule.name == "vanilla-uct"  # every action admitted
    data = gated.datasets[0]
    data.next_terminal[0] = True  # a success in the data: Q-hat prunes from now on
    assert gated._active_search() is gated._search and gated._search.rule.name == "qcp"
    with pytest.raises(ValueError, match="prune_from must be one of 'start'"):
        QCP("MlpPolicy", gym.make(env_id), admission={"prune_from": "never"})
