"""The SB3 baselines (dqn, ppo, ppo-shared): real (tiny) training on both games, the shared
TensorBoard tags read back from the event files, history, save/load, seeding, the factory and
override errors. No mocks."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import baselines
import qcp_envs  # noqa: F401  (registers the games)
from baselines import get_spec, load_agent, make_agent
from baselines.sb3 import BenchDQN, BenchPPO, SharedPPO
from qcp_agents.metrics import HISTORY_KEYS
from qcp_agents.metrics import REWARD_VS_EXPLORED_TAG, REWARD_VS_SIMULATOR_TAG, TAGS


GAMES = ["qcp/CoopNav-3-v0", "qcp/DoorPassing-v0"]
ALGOS = ["dqn", "ppo", "ppo-shared"]
#: few steps, small batches: a few hundred team steps with real updates
TINY = {
    "dqn": dict(learning_starts=50, buffer_size=1_000, batch_size=32, target_update_interval=50, log_every=100),
    "ppo": dict(n_envs=2, n_steps=64, batch_size=64, n_epochs=2, log_every=100),
    "ppo-shared": dict(n_envs=2, n_steps=32, batch_size=64, n_epochs=2, log_every=100),
}
STEPS = 256


def tiny(name, env, seed=0, **kwargs):
    return make_agent(name, env, seed=seed, **{**TINY[name], **kwargs})


def params(agent):
    return [p.detach().clone() for p in agent.policy.parameters()]


def scalars(folder):
    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {tag: acc.Scalars(tag) for tag in acc.Tags()["scalars"]}


@pytest.mark.parametrize("game", GAMES)
@pytest.mark.parametrize("name", ALGOS)
def test_learns_and_writes_the_shared_tags(tmp_path, name, game):
    env = gym.make(game)
    agent = tiny(name, env, tensorboard_log=str(tmp_path))
    before = params(agent)
    agent.learn(STEPS, tb_log_name="run")
    assert any(not torch.equal(a, b) for a, b in zip(before, params(agent))), "no gradient step was taken"
    assert agent.num_timesteps >= STEPS * agent.rows_per_team_step

    hist = agent.history
    assert len(hist) >= 2 and all(set(HISTORY_KEYS) <= set(h) for h in hist)
    assert [h["iteration"] for h in hist] == list(range(1, len(hist) + 1))
    assert all(0.0 <= h["normalized_reward"] <= 1.0 for h in hist)
    steps = [h["simulator_steps"] for h in hist]
    assert steps == sorted(steps) and steps[-1] == hist[-1]["timesteps"] >= STEPS
    assert hist[-1]["explored_states"] == len(agent.explored) == sum(h["new_states"] for h in hist)
    assert 0 < hist[-1]["explored_states"] <= steps[-1] + 2 * agent.bench_n_envs + 1

    events = scalars(tmp_path / "run_1")
    for metric, tag in TAGS.items():
        assert tag in events, f"{tag} missing; got {sorted(events)}"
        assert [e.step for e in events[tag]] == [h["timesteps"] for h in hist]
        np.testing.assert_allclose([e.value for e in events[tag]], [h[metric] for h in hist], rtol=1e-5)
    explored = events[REWARD_VS_EXPLORED_TAG]
    assert [e.step for e in explored] == [h["explored_states"] for h in hist]
    assert [e.step for e in events[REWARD_VS_SIMULATOR_TAG]] == steps

    obs, _ = env.reset(seed=3)
    joint = agent.predict_joint(obs)
    assert joint.shape == (env.unwrapped.model.n_agents,) and env.action_space.contains(joint)
    env.step(joint)


@pytest.mark.parametrize("name", ALGOS)
def test_save_load_round_trip(tmp_path, name):
    game = "qcp/CoopNav-3-v0"
    agent = tiny(name, game)
    agent.learn(128)
    agent.save(tmp_path / "agent")
    loaded = load_agent(name, tmp_path / "agent", env=game)
    assert type(loaded) is get_spec(name).agent_class
    rng = np.random.default_rng(0)
    low, high = gym.make(game).observation_space.low, gym.make(game).observation_space.high
    team_obs = rng.integers(low, high + 1, size=(16, len(low))).astype(np.float32)
    np.testing.assert_array_equal(agent.predict_joint(team_obs), loaded.predict_joint(team_obs))
    own_obs = agent.env.reset()
    np.testing.assert_array_equal(agent.predict(own_obs, deterministic=True)[0],
                                  loaded.predict(own_obs, deterministic=True)[0])
    assert loaded.history == agent.history and len(loaded.explored) == len(agent.explored)
    loaded.learn(64)  # it can go on learning on the env it was given; history continues
    assert loaded.history[-1]["iteration"] > agent.history[-1]["iteration"]
    # without an env it still predicts
    bare = get_spec(name).agent_class.load(tmp_path / "agent")
    np.testing.assert_array_equal(agent.predict_joint(team_obs), bare.predict_joint(team_obs))


@pytest.mark.parametrize("name", ALGOS)
def test_same_seed_same_run(name):
    def run(seed):
        agent = tiny(name, "qcp/DoorPassing-v0", seed=seed)
        agent.learn(160)
        return agent

    a, b, c = run(1), run(1), run(2)
    assert [h["normalized_reward"] for h in a.history] == [h["normalized_reward"] for h in b.history]
    assert [h["explored_states"] for h in a.history] == [h["explored_states"] for h in b.history]
    assert all(torch.equal(x, y) for x, y in zip(params(a), params(b)))
    assert [h["normalized_reward"] for h in a.history] != [h["normalized_reward"] for h in c.history]


def test_factory_with_a_gym_id_and_registered_names():
    assert {"dqn", "ppo", "ppo-shared"} <= set(baselines.algorithm_names())
    agent = baselines.make_agent("dqn", "qcp/CoopNav-3-v0", seed=0)
    assert isinstance(agent, BenchDQN)
    assert agent.action_space == gym.spaces.Discrete(5**3)  # the flattened joint action
    assert agent.learning_rate == get_spec("dqn").defaults["learning_rate"]  # tuned, not SB3's default
    assert isinstance(make_agent("ppo", "qcp/DoorPassing-v0", seed=0, n_envs=1, batch_size=64), BenchPPO)
    shared = make_agent("ppo-shared", "qcp/DoorPassing-v0", seed=0, n_envs=1, batch_size=64)
    assert isinstance(shared, SharedPPO) and shared.env.num_envs == 2  # one row per robot
    assert make_agent("ppo", "qcp/CoopNav-3-v0", gamma=0.5, n_envs=1, batch_size=64).gamma == 0.5
    assert make_agent("dqn", "qcp/CoopNav-3-v0", gradient_steps=-1).gradient_steps == -1  # SB3's "as many as steps"


def test_absorbing_success_matches_the_planners_terminal_value():
    agent = tiny("dqn", "qcp/CoopNav-3-v0")
    wrapper = agent.env
    assert wrapper.enabled and wrapper.gamma == agent.gamma
    assert not tiny("dqn", "qcp/CoopNav-3-v0", absorbing_success=False).env.enabled


@pytest.mark.parametrize("overrides, match", [
    (dict(learning_rat=1e-3), "unknown hyperparameter 'learning_rat'.*learning_rate"),
    (dict(policy_kwargs=dict(net_arc=[8])), "unknown policy_kwargs entry 'net_arc'.*net_arch"),
    (dict(gamma=1.5), "gamma .* in \\[0, 1\\]"),
    (dict(learning_rate=-1), "learning_rate"),
    (dict(log_every=0), "log_every"),
    (dict(gradient_steps=0), "gradient_steps for 'dqn' must be an integer >= 1, got 0"),
    (dict(batch_size=True), "batch_size for 'dqn' must be an integer >= 1, got True"),
])
def test_bad_override_is_a_clear_error(overrides, match):
    with pytest.raises(ValueError, match=match):
        make_agent("dqn", "qcp/CoopNav-3-v0", **overrides)


def test_bad_env_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown game"):
        make_agent("ppo", "qcp/NoSuchGame-v0")
    with pytest.raises(ValueError, match="team env"):
        make_agent("ppo-shared", gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="unknown hyperparameter 'n_step'"):
        make_agent("ppo-shared", "qcp/CoopNav-3-v0", n_step=8)


def test_a_learner_checkpoint_holds_its_closed_window_and_resume_restores_what_the_docs_promise(tmp_path):
    """A checkpoint at a window's last step holds that window; a resumed DQN gets back its weights,
    optimizer, counters, exploration schedule, history and explored states (docs/baselines.md,
    "Resume"), and not its replay buffer, so what follows is a continuation, not a replay."""
    from train.checkpoints import Checkpoints

    agent = make_agent("dqn", "qcp/CoopNav-3-v0", seed=3, learning_starts=50, log_every=100)
    agent.learn(200, callback=Checkpoints(100, tmp_path, "dqn"))
    saved = load_agent("dqn", tmp_path / "dqn_200_steps.zip")
    assert [(h["iteration"], h["timesteps"]) for h in saved.history] == [(1, 100), (2, 200)]
    # saved after the gradient step that follows step 200's rollout, not where SB3 calls back for step 200
    assert saved.num_timesteps == agent.num_timesteps == 200 and saved._n_updates == agent._n_updates
    assert saved.exploration_rate == agent.exploration_rate and len(saved.explored) == len(agent.explored)
    for a, b in zip(agent.policy.state_dict().values(), saved.policy.state_dict().values()):
        assert torch.equal(a, b)
    assert saved.policy.optimizer.state_dict()["state"].keys() == agent.policy.optimizer.state_dict()["state"].keys()
    assert saved.replay_buffer.size() == 0 < agent.replay_buffer.size()  # documented: not restored
    saved.learn(100, reset_num_timesteps=False)
    assert [h["iteration"] for h in saved.history] == [1, 2, 3] and saved.history[-1]["timesteps"] == 300
