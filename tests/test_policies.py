"""What the agents' Q-functions are fitted on (qcp_agents.policies): afterstate inputs seen from each
robot against the paper's per-action regression over the team features, measured the way
benchmarks/ranking_bench.py measures it (argmax Q-hat against the exact best one-step action)."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

import qcp_envs
from benchmarks.ranking_bench import agreement, chance, exact_one_step
from qcp_agents.policies import GMMPolicy, MlpPolicy


def fitted(policy_cls, game, n_states, **kwargs):
    """Robot 0's Q-function fitted on uniform start states x every action, exact one-step rewards."""
    features = game.features(game.sample_initial_states(np.random.default_rng(1), n_states))
    policy = policy_cls(game.n_agents, game.n_features, game.n_actions, seed=0, game=game, **kwargs)
    actions = np.tile(np.arange(game.n_actions), n_states)
    policy.fit(0, np.repeat(features, game.n_actions, axis=0), actions, exact_one_step(game, features).reshape(-1))
    return policy


@pytest.fixture(scope="module")
def coopnav():
    game = qcp_envs.make_model("qcp/CoopNav-3-v0")
    test = game.features(game.sample_initial_states(np.random.default_rng(2), 1000))
    return game, test, exact_one_step(game, test)


def test_afterstates_seen_from_the_robot_rank_actions_where_the_papers_regression_cannot(coopnav):
    game, test, exact = coopnav
    assert 0.25 < chance(exact) < 0.35
    default = fitted(GMMPolicy, game, 500)
    assert default.inputs == "afterstate" and default.view == "agent"
    assert agreement(default.q_values(0, test)[0], exact) > 0.95
    paper = fitted(GMMPolicy, game, 500, inputs="state", view="team")
    assert agreement(paper.q_values(0, test)[0], exact) < 0.5  # about chance (docs/q_functions.md)
    mlp = fitted(MlpPolicy, game, 500)
    assert agreement(mlp.q_values(0, test)[0], exact) > 0.95


def test_afterstate_inputs_are_the_models_successors_seen_by_the_agent(coopnav):
    game, test, _ = coopnav
    policy = MlpPolicy(3, 12, 5, seed=0, game=game)
    state = np.array([[1, 1, 3, 1, 0, 0, 0, 3, 2, 3, 2, 3]], dtype=float)  # robot 2 already home
    inputs = policy.inputs_of(0, np.repeat(state, 5, axis=0), np.arange(5))
    # robot 0 at (1, 1), target (3, 1): offset (2, 0); up, down, right, left shift it, noop keeps it
    assert inputs.tolist() == [[2, 0], [2, -1], [2, 1], [1, 0], [3, 0]]
    assert policy.q_functions[0].n_actions == 1  # one regression shared by every action
    blocked = np.array([[1, 1, 3, 1, 2, 1, 2, 1, 0, 3, 0, 3]], dtype=float)  # robot 1 sits right of robot 0
    assert policy.inputs_of(0, blocked, np.array([3])).tolist() == [[2, 0]]  # the move is blocked: no change


def test_policy_options_are_checked_by_name():
    handover = qcp_envs.make_model("qcp/YoubotHandover-v0")
    assert MlpPolicy(2, 5, 10, game=handover).inputs == "state"  # auto: no afterstates in the hand-over
    with pytest.raises(ValueError, match="inputs='afterstate' needs a game with afterstates"):
        MlpPolicy(2, 5, 10, game=handover, inputs="afterstate")
    with pytest.raises(ValueError, match="inputs must be one of"):
        MlpPolicy(2, 5, 10, game=handover, inputs="sideways")
    with pytest.raises(ValueError, match="view must be one of"):
        MlpPolicy(2, 5, 10, game=handover, view="bird")
    assert GMMPolicy(2, 5, 10).inputs == "state"  # no game: the paper's per-action regression


def test_a_fitted_policy_pickles_with_its_game(coopnav):
    game, test, _ = coopnav
    policy = fitted(GMMPolicy, game, 200)
    copy = pickle.loads(pickle.dumps(policy))
    assert np.array_equal(copy.q_values(0, test)[0], policy.q_values(0, test)[0])


def test_the_answer_cache_survives_being_full(coopnav):
    game, test, _ = coopnav
    policy = fitted(MlpPolicy, game, 200)
    policy.cache_size = 8
    expected = policy.q_values(0, test[:12])[0]
    policy.all_q_values(test[:6])  # 6 cached
    mean, _ = policy.all_q_values(np.vstack([test[:6], test[6:12], test[:2]]))  # overflows: cleared, all recomputed
    assert np.allclose(mean[:12, 0], expected) and np.allclose(mean[12:, 0], expected[:2])
    assert np.array_equal(policy.greedy(test[:12]), policy.all_q_values(test[:12])[0].argmax(axis=2))


@pytest.mark.parametrize("policy_cls, kwargs", [(MlpPolicy, {}), (GMMPolicy, {}),
                                                (GMMPolicy, {"inputs": "state", "view": "team"})])
def test_values_are_the_means_of_q_values(coopnav, policy_cls, kwargs):
    """``values`` (what the Eq. 1 relabel asks, without variances) agrees with ``q_values``, for every
    action and for given pairs."""
    game, test, _ = coopnav
    policy = fitted(policy_cls, game, 200, **kwargs)
    mean, _ = policy.q_values(0, test[:300])
    np.testing.assert_allclose(policy.values(0, test[:300]), mean, rtol=1e-5, atol=1e-6)
    actions = np.random.default_rng(0).integers(0, game.n_actions, 300)
    np.testing.assert_allclose(policy.values(0, test[:300], actions), mean[np.arange(300), actions], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("policy_cls, kwargs", [(MlpPolicy, {}), (GMMPolicy, {"inputs": "state", "view": "team"})])
def test_support_radius_marks_only_the_actions_whose_inputs_the_data_lacks(coopnav, policy_cls, kwargs):
    """With ``support_radius`` an (s, a) whose input row is far from every fitted input reports an
    infinite variance (Q-CP's margin admits it), one inside the data a finite one; the
    answer does not depend on the cache, and without the option nothing changes."""
    game, test, _ = coopnav
    rng = np.random.default_rng(3)
    features = game.features(game.sample_initial_states(rng, 40))
    actions = np.zeros(len(features), dtype=np.int64)  # robot 0 only ever tried action 0
    targets = rng.random(len(features))
    policy = policy_cls(game.n_agents, game.n_features, game.n_actions, seed=0, game=game, support_radius=1e-6,
                        **kwargs)
    policy.fit(0, features, actions, targets)
    _, var = policy.q_values(0, features)
    assert np.isfinite(var[:, 0]).all()  # the pairs it was fitted on are supported
    unsupported = policy.unsupported(0, features)
    assert not unsupported[:, 0].any() and unsupported[:, 1:].any()
    assert np.isinf(var[unsupported]).all()
    team_var = policy.all_q_values(features)[1][:, 0]
    np.testing.assert_array_equal(np.isinf(team_var), unsupported)
    plain = policy_cls(game.n_agents, game.n_features, game.n_actions, seed=0, game=game, **kwargs)
    plain.fit(0, features, actions, targets)
    assert np.isfinite(plain.q_values(0, features)[1]).all() and not plain.unsupported(0, features).any()
    with pytest.raises(ValueError, match="support_radius must be a positive number"):
        policy_cls(game.n_agents, game.n_features, game.n_actions, game=game, support_radius=0)


def test_q_cp_admits_every_action_it_has_no_data_for():
    """At a node whose every other action is unsupported the rule admits them all, whatever lambda."""
    from qcp_agents.expansion import QCPAdmissible

    rule = QCPAdmissible(lambda_0=1.0, eps_admissible=0.0)
    mean = np.array([1.0, 0.0, -5.0, 0.5])
    rng = np.random.default_rng(0)
    assert rule.admissible(mean, np.array([1e-4, 1e-4, 1e-4, 1e-4]), rng, 9).tolist() == [0]
    assert rule.admissible(mean, np.array([1e-4, np.inf, np.inf, 1e-4]), rng, 9).tolist() == [0, 1, 2]


def test_a_loaded_planner_knows_where_its_q_hat_has_data(tmp_path):
    """The support is rebuilt from the saved datasets: the loaded planner admits as the saved one."""
    from qcp_agents import QCP

    agent = QCP("MlpPolicy", "qcp/DoorPassing-v1", policy_steps=3, n_simulations=4, rollout={"length": 2}, seed=0,
                policy_kwargs={"support_radius": 0.5}).learn(6)
    agent.save(tmp_path / "agent")
    loaded = QCP.load(tmp_path / "agent")
    game = agent.game
    features = game.features(game.sample_initial_states(np.random.default_rng(4), 30))
    features = np.concatenate([features, agent.datasets[0].features[:30]])
    for j in range(game.n_agents):
        np.testing.assert_array_equal(loaded.policy.unsupported(j, features), agent.policy.unsupported(j, features))
    assert agent.policy.unsupported(0, features).any() and not agent.policy.unsupported(0, features).all()
