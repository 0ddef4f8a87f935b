"""Alg. 1's data (qcp_agents.dataset): the aggregated datasets, their samples' Q-hat inputs as codes
into the distinct rows, and Eq. 1's targets."""

from __future__ import annotations

import numpy as np
import pytest

import qcp_envs
from benchmarks.ranking_bench import exact_one_step
from qcp_agents.dataset import AggregatedDataset, InputCodes, q_learning_targets
from qcp_agents.policies import GMMPolicy, MlpPolicy
from test_policies import fitted


@pytest.fixture(scope="module")
def coopnav():
    game = qcp_envs.make_model("qcp/CoopNav-3-v0")
    test = game.features(game.sample_initial_states(np.random.default_rng(2), 1000))
    return game, test, exact_one_step(game, test)


def test_the_dataset_aggregates_every_iteration_s_samples_with_their_iteration():
    data = AggregatedDataset(2)
    for iteration, n in ((1, 3), (2, 2)):
        data.extend(iteration, features=np.ones((n, 2)), actions=np.arange(n), rewards=np.zeros(n),
                    next_features=np.zeros((n, 2)), next_terminal=np.zeros(n, bool), search_values=np.zeros(n),
                    targets=np.zeros(n))
    assert len(data) == 5 and data.iterations.tolist() == [1, 1, 1, 2, 2] and data.features.shape == (5, 2)


def test_eq_1_moves_alpha_of_the_way_to_the_return_and_a_success_is_absorbing():
    data = AggregatedDataset(1)
    data.extend(1, features=np.zeros((2, 1)), actions=np.zeros(2, dtype=np.int64), rewards=np.array([0.5, 1.0]),
                next_features=np.zeros((2, 1)), next_terminal=np.array([False, True]), search_values=np.array([2.0, 3.0]),
                targets=np.zeros(2))
    q_sa, q_next = np.array([1.0, 1.0]), np.array([2.0, 7.0])
    got = q_learning_targets(data, slice(None), q_sa, q_next, alpha=0.2, gamma=0.8)
    # r + gamma max Q(s'); a terminal s' is worth r / (1 - gamma) (q_next unused there)
    np.testing.assert_allclose(got, [1 + 0.2 * (0.5 + 0.8 * 2.0 - 1), 1 + 0.2 * (1.0 + 0.8 * 1.0 / 0.2 - 1)])
    searched = q_learning_targets(data, slice(1, None), q_sa[1:], q_next[1:], 0.2, 0.8, target="search_value")
    np.testing.assert_allclose(searched, [1 + 0.2 * (3.0 - 1)])


@pytest.mark.parametrize("policy_cls, kwargs", [(MlpPolicy, {}), (GMMPolicy, {"inputs": "state", "view": "team"})])
def test_the_relabel_s_encoded_inputs_give_the_policy_s_values(coopnav, policy_cls, kwargs):
    """The Eq. 1 relabel predicts each distinct input row once, from codes kept as the dataset grows
    (qcp_agents.dataset.InputCodes): the same Q-hat(s, a) and max_a' Q-hat(s', a') as ``values``."""
    game, test, _ = coopnav
    policy = fitted(policy_cls, game, 200, **kwargs)
    rng = np.random.default_rng(3)
    data, codes = AggregatedDataset(game.n_features), InputCodes()
    for part in (slice(0, 120), slice(120, 300)):  # two iterations' samples, with repeated states
        n = part.stop - part.start
        features = test[rng.integers(0, 150, n)]
        data.extend(1, features=features, actions=rng.integers(0, game.n_actions, n), rewards=np.zeros(n),
                    next_features=test[rng.integers(0, 150, n)], next_terminal=np.zeros(n, bool),
                    search_values=np.zeros(n), targets=np.zeros(n))
        codes.extend(policy, 0, data)
        assert len(codes) == len(data) and len(codes.table) <= 2 * 150 * game.n_actions  # each distinct row once
        for rows in (slice(None), slice(part.start, None)):
            q_sa, q_next = codes.values(policy, 0, data, rows)
            np.testing.assert_allclose(q_sa, policy.values(0, data.features[rows], data.actions[rows]), rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(q_next, policy.values(0, data.next_features[rows]).max(axis=1), rtol=1e-5, atol=1e-6)
    at_once = InputCodes()  # a reloaded dataset, encoded in one go: the same table, row for row
    at_once.extend(policy, 0, data)
    np.testing.assert_array_equal(at_once.table, codes.table)
    np.testing.assert_array_equal(at_once.pair, codes.pair)
    np.testing.assert_array_equal(at_once.after, codes.after)




def test_an_n_step_sample_discounts_its_bootstrap_by_gamma_to_the_n():
    data = AggregatedDataset(1)
    data.extend(1, features=np.zeros((2, 1)), actions=np.zeros(2, dtype=np.int64), rewards=np.array([0.9, 1.2]),
                next_features=np.zeros((2, 1)), next_terminal=np.array([False, True]), search_values=np.zeros(2),
                steps=np.array([3, 2]), last_rewards=np.array([0.3, 1.0]), targets=np.zeros(2))
    got = q_learning_targets(data, slice(None), np.zeros(2), np.array([2.0, 9.0]), alpha=1.0, gamma=0.5)
    # 3 steps, then max Q-hat = 2 at gamma^3; 2 steps ending in a success worth its last reward / (1 - gamma)
    np.testing.assert_allclose(got, [0.9 + 0.125 * 2.0, 1.2 + 0.25 * 1.0 / 0.5])
    one_step = AggregatedDataset(1)  # a search's edge: one step, its own reward the terminal's
    one_step.extend(1, features=np.zeros((1, 1)), actions=np.zeros(1, dtype=np.int64), rewards=np.array([0.5]),
                    next_features=np.zeros((1, 1)), next_terminal=np.array([True]), search_values=np.zeros(1),
                    targets=np.zeros(1))
    assert one_step.steps.tolist() == [1] and one_step.last_rewards.tolist() == [0.5]


@pytest.mark.parametrize("policy_cls, kwargs", [(MlpPolicy, {}), (MlpPolicy, {"inputs": "state"}),
                                                (GMMPolicy, {"inputs": "state", "view": "team"})])
def test_the_relabel_and_the_refit_on_coded_inputs_are_the_arrays_bits(coopnav, policy_cls, kwargs):
    """The planner's refit reads its InputCodes: the relabel's compiled gathers and maxima give
    numpy's bits (``values_from`` of the gathered predictions, ``max``), and a fit on the coded
    inputs (``fit_inputs`` with CodedRows) is ``fit_all``'s on the features, weight for weight."""
    game, test, _ = coopnav
    rng = np.random.default_rng(4)
    n = 400
    data, codes = AggregatedDataset(game.n_features), InputCodes()
    data.extend(1, features=test[rng.integers(0, 150, n)], actions=rng.integers(0, game.n_actions, n),
                rewards=np.zeros(n), next_features=test[rng.integers(0, 150, n)], next_terminal=np.zeros(n, bool),
                search_values=np.zeros(n), targets=np.zeros(n))
    targets = rng.normal(size=n)
    policies = [policy_cls(game.n_agents, game.n_features, game.n_actions, seed=0, game=game, **kwargs) for _ in range(2)]
    codes.extend(policies[0], 0, data)
    for refit in range(2):
        policies[0].fit_all([(0, data.features, data.actions, targets + refit)])
        policies[1].fit_inputs([(0, codes.inputs(), data.features, data.actions, targets + refit)])
        for p, q in zip(*(pol.q_functions for pol in policies)):
            np.testing.assert_array_equal(p.predict(codes.table)[0], q.predict(codes.table)[0])
            np.testing.assert_array_equal(p.predict_mean(codes.table), p.predict(codes.table)[0])
        policy = policies[1]
        q = policy.q_functions[0].predict(codes.table)[0]
        q_sa, q_next = codes.values(policy, 0, data, slice(None))
        want_sa = policy.values_from(q[codes.pair[:, 0]], data.actions)
        want_next = policy.values_from(q[codes.after.ravel()]).reshape(n, -1).max(axis=1)
        np.testing.assert_array_equal(q_sa.view(np.uint64), want_sa.view(np.uint64))
        np.testing.assert_array_equal(q_next.view(np.uint64), want_next.view(np.uint64))


def test_the_relabel_s_compiled_maxima_leave_zeros_and_nans_to_numpy():
    """Of equal maxima -0.0 and +0.0 numpy's SIMD loop keeps one or the other: the compiled pass
    says where a maximum is zero or a NaN is among the candidates, and the relabel then takes
    numpy's path."""
    from qcp_agents.q_functions.kernels import coded_values

    q = np.array([[0.5], [-0.0], [0.0], [np.nan], [-1.0]])
    acts = np.zeros(1, dtype=np.int64)
    out_sa, out_next = np.empty(1), np.empty(1)
    for after, exact, want in (([0, 4, 1], True, 0.5), ([1, 2, 4], False, None), ([4, 3, 0], False, None)):
        got = coded_values(q, np.array([0]), np.array([after]), acts, False, out_sa, out_next)
        assert got == exact and out_sa[0] == 0.5
        if exact:
            assert out_next[0] == want


def test_the_dataset_s_columns_are_the_concatenations_of_its_samples():
    """extend appends into buffers with room to spare: every column is the concatenation of what
    was given (dtype promoted as np.concatenate does), a column set from outside is taken as it
    is, and the buffers are no attribute (vars, what a model file saves, holds the columns)."""
    rng = np.random.default_rng(5)
    data, given = AggregatedDataset(3), []
    for step in range(40):
        n = int(rng.integers(0, 30))
        part = dict(features=rng.normal(size=(n, 3)), actions=rng.integers(0, 5, n), rewards=rng.normal(size=n),
                    next_features=rng.normal(size=(n, 3)), next_terminal=rng.random(n) < 0.1,
                    search_values=rng.normal(size=n), targets=np.zeros(n))
        if step == 20:
            data.targets = data.targets.copy()  # set from outside: not the buffer's any more
        data.extend(step, **part)
        data.targets[:] = step  # the planner's relabel writes in place
        given.append(part)
    for name in ("features", "actions", "rewards", "next_features", "next_terminal", "search_values"):
        want = np.concatenate([p[name] for p in given])
        got = getattr(data, name)
        assert got.dtype == want.dtype and got.shape == want.shape
        np.testing.assert_array_equal(got, want)
    assert (data.targets == 39).all() and len(data) == sum(len(p["actions"]) for p in given)
    assert sorted(vars(data)) == sorted(vars(AggregatedDataset(3)))
    data.extend(40, features=np.zeros((2, 3)), actions=np.array([1.5, 2.5]), rewards=np.zeros(2),
                next_features=np.zeros((2, 3)), next_terminal=np.zeros(2, bool), search_values=np.zeros(2),
                targets=np.zeros(2))
    assert data.actions.dtype == np.float64 and data.actions[-1] == 2.5  # promoted, as np.concatenate


def test_the_input_codes_number_rows_by_first_use_byte_for_byte():
    """InputCodes' table (compiled: slots kept from extend to extend, grown and rehashed) is the
    distinct rows in order of first use, equal meaning byte for byte (0.0 and -0.0 apart)."""
    rng = np.random.default_rng(6)
    codes, seen, want = InputCodes(), {}, []
    for n in (1, 3, 50, 400, 2000, 7):
        x = rng.integers(-3, 4, (n, 4)).astype(float)
        x[rng.random(x.shape) < 0.2] = -0.0
        got = codes._codes(x, n)
        for row in x:
            want.append(seen.setdefault(row.tobytes(), len(seen)))
        np.testing.assert_array_equal(got.ravel(), want[-n:])
    table = np.frombuffer(b"".join(seen), dtype=np.float64).reshape(-1, 4)
    np.testing.assert_array_equal(codes.table.view(np.uint64), table.view(np.uint64))
