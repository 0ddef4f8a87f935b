"""What users meet when things go wrong: fuzzed env input, calls out of order, interrupted learning,
degenerate data, leaked physics clients."""

from __future__ import annotations

import importlib
import math

import gymnasium as gym
import numpy as np
import pybullet
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import qcp_envs
from helpers import SUITE_GAME_IDS, game_module
from qcp_agents import QCP

GAME_IDS = SUITE_GAME_IDS  # the paper's games and CoopNav-8

junk = st.one_of(
    st.none(), st.booleans(), st.text(max_size=3), st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-10**12, max_value=10**12), st.lists(st.integers(-3, 12), max_size=4),
    st.dictionaries(st.text(max_size=3), st.integers(0, 4), max_size=3), st.binary(max_size=3),
    st.tuples(st.integers(-2, 12), st.floats(allow_nan=True)),
)


def _module(env_id):
    return game_module(env_id)


@pytest.fixture(scope="module")
def parallel_envs():
    envs = {env_id: _module(env_id).parallel_env() for env_id in GAME_IDS}
    yield envs
    for env in envs.values():
        env.close()


@pytest.mark.parametrize("env_id", GAME_IDS)
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(values=st.lists(junk, min_size=0, max_size=4), extra=st.booleans())
def test_fuzzed_parallel_actions_are_valid_or_refused(parallel_envs, env_id, values, extra):
    env = parallel_envs[env_id]
    env.reset(seed=0)
    before = env.model.features(env._episode.state[None]).copy()
    actions = dict(zip(env.agents, values))
    if extra:
        actions["intruder"] = 0
    n = env.model.n_actions
    valid = (not extra and len(actions) == len(env.agents)
             and all(_is_valid_action(v, n) for v in actions.values()))
    if valid:
        out = env.step(actions)
        assert all(np.all(np.isfinite(o)) for o in out[0].values())
    else:
        with pytest.raises(ValueError):
            env.step(actions)
        assert np.array_equal(env.model.features(env._episode.state[None]), before), "a refused step changed the state"


def _is_valid_action(value, n):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    if isinstance(value, float) and (not math.isfinite(value) or value != int(value)):
        return False
    return 0 <= value < n


@pytest.mark.parametrize("env_id", GAME_IDS)
@settings(max_examples=40, deadline=None)
@given(action=st.one_of(junk, st.lists(st.one_of(st.integers(-2, 12), st.floats()), min_size=0, max_size=4)))
def test_fuzzed_team_actions_are_valid_or_refused(env_id, action):
    env = gym.make(env_id).unwrapped
    env.reset(seed=1)
    state = env.state
    try:
        joint = env.model.check_joint_actions(action)
    except ValueError:
        with pytest.raises(ValueError):
            env.step(action)
        assert np.array_equal(env.state, state)
    else:
        assert joint.shape == (env.model.n_agents,)
        env.step(action)
    env.close()


@pytest.mark.parametrize("env_id", GAME_IDS)
def test_render_after_close_and_double_close(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    env.close()
    env.close()  # closing twice is harmless
    frame = env.render()  # documented: rendering reopens what it needs (a fresh physics client)
    assert frame.dtype == np.uint8
    env.close()


def test_hundreds_of_youbot_envs_leak_no_physics_clients():
    from qcp_envs import youbot_handover_v0

    def connected():
        return sum(pybullet.getConnectionInfo(i)["isConnected"] for i in range(64))

    start = connected()
    for i in range(150):
        env = youbot_handover_v0.parallel_env(render_mode="rgb_array")
        env.reset(seed=i)
        if i % 10 == 0:
            env.render()
        env.close()
    assert connected() == start


# ---------------------------------------------------------------- agents
SMALL = dict(policy_steps=3, n_simulations=5, rollout={"length": 3})


class InterruptAfter:
    """Raises KeyboardInterrupt inside the model's search after ``calls`` team searches (every
    agent's search from one state)."""

    def __init__(self, model, calls):
        self.model, self.left = model, calls
        self.original = model._search.run_team
        model._search.run_team = self

    def __call__(self, *args, **kwargs):
        self.left -= 1
        if self.left < 0:
            raise KeyboardInterrupt
        return self.original(*args, **kwargs)

    def restore(self):
        self.model._search.run_team = self.original


def test_keyboard_interrupt_loses_at_most_the_iteration_in_progress():
    """With one refit per iteration the agent changes only when an iteration completes (the
    default refits after every step and keeps the steps done; docs/algorithm.md)."""
    once = dict(SMALL, learning={"refit": "iteration"})
    straight = QCP("GMMPolicy", gym.make("qcp/CoopNav-3-v0"), seed=2, **once)
    straight.learn(9)
    model = QCP("GMMPolicy", gym.make("qcp/CoopNav-3-v0"), seed=2, **once)
    interrupt = InterruptAfter(model, calls=2 * 3 + 1)  # two iterations (3 steps each) and a bit
    with pytest.raises(KeyboardInterrupt):
        model.learn(9)
    interrupt.restore()
    assert model.iteration == 2 and len(model.history) == 2
    assert set(model.datasets[0].iterations.tolist()) == {1, 2}  # nothing of the interrupted iteration
    assert model._completed_timesteps == 6  # the next learn() restarts from there
    model.learn(3, reset_num_timesteps=False)  # picks up at the interrupted iteration
    assert model.iteration == 3 and model.num_timesteps == 9
    probe = straight.datasets[0].features
    for j in range(3):
        assert np.array_equal(model.policy.q_values(j, probe)[0], straight.policy.q_values(j, probe)[0])


def test_degenerate_data_never_crashes_learning():
    # one step per iteration, a 2-robot 2x2 grid: tiny, repetitive datasets
    from qcp_envs import coop_nav_3_v0

    env = coop_nav_3_v0.team_env(n_agents=2, grid_size=2)
    model = QCP("GMMPolicy", env, seed=0, policy_steps=1, n_simulations=2, rollout={"length": 1}, horizon=1,
                policy_kwargs=dict(max_components=5))
    model.learn(6)
    mean, var = model.policy.q_values(0, np.zeros((3, 8)))
    assert np.all(np.isfinite(mean)) and np.all(var >= 0)


def test_memory_grows_only_with_the_aggregated_dataset_and_distinct_states():
    import gc
    import pickle
    import tracemalloc

    agent = QCP("GMMPolicy", gym.make("qcp/CoopNav-3-v0"), seed=0, policy_steps=4, n_simulations=8)
    agent.learn(4)

    def footprint():
        agent.policy._cache.clear()  # bounded (cache_size), not growth
        gc.collect()
        data = sum(sum(v.nbytes for v in vars(d).values() if isinstance(v, np.ndarray)) for d in agent.datasets)
        model = len(pickle.dumps(agent.policy))  # the fitted mixtures: their size follows K, not N
        return tracemalloc.get_traced_memory()[0], data + model, len(agent.distinct)

    tracemalloc.start()
    try:
        heap0, data0, explored0 = footprint()
        agent.learn(16, reset_num_timesteps=False)
        heap1, data1, explored1 = footprint()
    finally:
        tracemalloc.stop()
    explained = (data1 - data0) + 250 * (explored1 - explored0)  # a set entry: key bytes + slot
    assert heap1 - heap0 < explained + 300_000, (heap1 - heap0, explained)


def test_smaller_inputs(tmp_path):
    """Numpy seeds, empty batches, NaN states, a damaged TensorBoard record, a resume without logs."""
    from baselines import make_agent
    from qcp_envs import make_model
    from train.__main__ import _damaged_inside, truncate_tensorboard

    small = dict(policy_steps=2, n_simulations=3, rollout={"length": 2})
    agent = QCP("GMMPolicy", "qcp/CoopNav-3-v0", seed=np.int64(3), **small).learn(2)
    assert agent.seed == 3 and type(agent.seed) is int
    assert make_agent("random-uct", "qcp/CoopNav-3-v0", seed=np.int32(4), **small).seed == 4
    for bad in (1.5, -1, True, "3"):
        with pytest.raises(ValueError, match="seed must be a non-negative integer"):
            QCP("GMMPolicy", "qcp/CoopNav-3-v0", seed=bad, **small)
    joint, _ = agent.predict(np.zeros((0, 12)), deterministic=True)
    assert joint.shape == (0, 3)
    mean, var = agent.q_function(0).predict(np.zeros((0, 12)))
    assert mean.shape == var.shape == (0, 5)
    game = make_model("qcp/DoorPassing-v1")
    state = game.sample_initial_states(np.random.default_rng(0), 1)[0]
    state[0] = np.nan
    with pytest.raises(ValueError, match="state must be a finite raw state.*NaN"):
        game.step(state, np.zeros(game.n_agents, dtype=int), np.random.default_rng(0))

    # an event file damaged in its middle is left whole; one cut at its end is cut to its last record
    from tensorboard.summary.writer.event_file_writer import EventFileWriter
    from tensorboard.compat.proto import event_pb2, summary_pb2

    folder = tmp_path / "tb"
    writer = EventFileWriter(str(folder))
    for step in range(1, 6):
        value = summary_pb2.Summary.Value(tag="bench/normalized_reward", simple_value=0.1 * step)
        writer.add_event(event_pb2.Event(step=step, summary=summary_pb2.Summary(value=[value])))
    writer.close()
    path = next(folder.glob("events.out.tfevents.*"))
    whole = path.read_bytes()
    damaged = bytearray(whole)
    damaged[len(whole) // 2] ^= 0xFF
    path.write_bytes(bytes(damaged))
    from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader

    assert _damaged_inside(path, list(RawEventFileLoader(str(path)).Load()))
    agent.history, agent.num_timesteps = [], 2
    truncate_tensorboard(folder, agent)
    assert path.read_bytes() == bytes(damaged)  # not cut where the damage is
    path.write_bytes(whole[:-7])  # a write killed in its last record
    assert not _damaged_inside(path, list(RawEventFileLoader(str(path)).Load()))
