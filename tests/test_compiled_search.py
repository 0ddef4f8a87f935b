"""The compiled search is the Python search: same trees, same results, on fixed seeds.

``CompiledUCTSearch`` runs :class:`UCTSearch`'s algorithm as one numba call, drawing from the same
Generator in the same order, with the game's own kernel and the policy's own Q-hat arithmetic; so
equality is exact by construction (no tolerance), on any CPU.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest

from baselines import make_agent
from baselines.testing import search_summary
from qcp_agents.compiled_search import CompiledUCTSearch
from qcp_agents.q_functions.kernels import ensemble_stats, mlp_members
from qcp_agents.uct import UCTSearch

GAMES = {"coopnav": "qcp/CoopNav-3-v0", "door": "qcp/DoorPassing-v1", "handover": "qcp/YoubotHandover-v0"}


def _trained(algo, game, iterations=2, **kw):
    gmr = algo == "qcp-paper" or kw.get("policy") == "GMMPolicy"  # GMR: no network to cut short
    policy_kwargs = {**({} if gmr else {"max_steps": 40, "min_steps": 20}), **kw.pop("policy_kwargs", {})}
    if policy_kwargs:
        kw["policy_kwargs"] = policy_kwargs
    agent = make_agent(algo, GAMES[game], seed=0, policy_steps=3, n_simulations=12, **kw)
    agent.learn(agent.policy_steps * iterations)
    return agent


_summary = search_summary  # every field of a SearchResult, as plain values


def _both(agent, n_states=4):
    """Every agent's results of the Python search and of the compiled one, from the same states
    and seeds (a team search per state)."""
    python = UCTSearch(agent.game, agent.search_config, agent.rule)
    compiled = CompiledUCTSearch(agent.game, agent.search_config, agent.rule)
    assert compiled.compiles(agent.policy, agent.iteration + 1)
    states = agent.game.sample_initial_states(np.random.default_rng(1), n_states)
    out = []
    for search in (python, compiled):
        out.append([[_summary(r) for r in search.run_team(s, agent.policy, np.random.default_rng(i), agent.iteration + 1)]
                    for i, s in enumerate(states)])
    return out


CASES = [
    ("vanilla-uct", "coopnav", {}),
    ("random-uct", "coopnav", {}),
    ("td-search", "coopnav", {}),
    ("qcp", "coopnav", {}),
    ("qcp", "coopnav", {"admission": {"delta": "variance", "lambda_schedule": "linear"}, "rollout": {"tail": "value"}}),
    ("qcp-q0", "coopnav", {}),
    ("qcp", "coopnav", {"policy_kwargs": {"view": "team"}}),  # inputs: the team's features, not the agent view
    ("vanilla-uct", "door", {}),
    ("qcp", "door", {"admission": {"random_admission": "each", "threshold": "max"}, "eps_admissible": 0.2,
                     "learning": {"samples": "tree"}}),
    ("vanilla-uct", "handover", {"learning": {"samples": "tree"}}),
    ("qcp", "handover", {}),
    ("qcp-q0", "handover", {}),
    # the paper's GMR: per-action mixtures on the team's state (qcp-paper), and on afterstates
    ("qcp-paper", "coopnav", {}),
    ("qcp", "door", {"policy": "GMMPolicy"}),
    ("qcp-paper", "handover", {"policy_kwargs": {"inputs": "state", "view": "team", "support_radius": 0.5}}),
    # the data-support test: the hand-over's (state inputs, a KD-tree per action), afterstates on the door
    ("qcp", "handover", {"policy_kwargs": {"support_radius": 0.3}, "learning": {"samples": "tree"}}),
    ("qcp", "door", {"policy_kwargs": {"support_radius": 0.3}, "admission": {"threshold": "max"}}),
]


@pytest.mark.parametrize("algo, game, kw", CASES, ids=[f"{a}-{g}-{i}" for i, (a, g, _) in enumerate(CASES)])
def test_the_compiled_search_builds_the_python_search_s_trees(algo, game, kw):
    python, compiled = _both(_trained(algo, game, **kw))
    assert python == compiled


def test_an_untrained_team_searches_the_same_too():
    agent = make_agent("qcp", GAMES["coopnav"], seed=3, n_simulations=8)
    python, compiled = _both(agent, n_states=2)
    assert python == compiled


def test_a_planner_learns_the_same_with_either_search():
    """The planner's searches are compiled; swapping in the Python search changes nothing it learns."""
    agents = [make_agent("qcp", GAMES["door"], seed=5, policy_steps=3, n_simulations=8,
                         policy_kwargs={"max_steps": 30, "min_steps": 10}) for _ in range(2)]
    reference = agents[1]
    reference._search = UCTSearch(reference.game, reference.search_config, reference.rule)
    for agent in agents:
        agent.learn(9)
    for key in ("new_expanded_states", "distinct_states", "new_distinct_states", "simulator_transitions"):
        assert [h[key] for h in agents[0].history] == [h[key] for h in reference.history], key
    assert [h["normalized_reward"] for h in agents[0].history] == [h["normalized_reward"] for h in reference.history]
    np.testing.assert_array_equal(agents[0].datasets[0].targets, reference.datasets[0].targets)


def test_what_does_not_compile_runs_the_python_search():
    # an ensemble whose variance is its own (not the gap): no compiled Q-hat
    agent = make_agent("qcp", GAMES["coopnav"], seed=0, n_simulations=6, policy_kwargs={"action_variance": "approximator"})
    search = agent._search
    assert isinstance(search, CompiledUCTSearch) and not search.compiles(agent.policy)
    state = agent.game.initial_state(np.random.default_rng(0))
    reference = UCTSearch(agent.game, agent.search_config, agent.rule)
    got = [_summary(r) for r in search.run_team(state, agent.policy, np.random.default_rng(0))]
    assert got == [_summary(r) for r in reference.run_team(state, agent.policy, np.random.default_rng(0))]


@pytest.mark.parametrize("game, inputs", [("handover", "state"), ("door", "afterstate")])
def test_the_compiled_support_test_is_the_kd_trees(game, inputs):
    """With ``support_radius`` the compiled search marks the same actions unsupported as the
    policy's scikit-learn KD-trees (infinite variance), at states near the data and far from it."""
    from qcp_agents.compiled_search import _team_q

    agent = _trained("qcp", game, policy_kwargs={"support_radius": 0.3}, learning={"samples": "tree"})
    policy, search = agent.policy, agent._search
    assert policy.inputs == inputs and search.compiles(policy, agent.iteration + 1)
    search._policy_kernel(policy)  # the kernel and its caches, by reference as the search takes them
    q, cache = search._q_ref, search._cache_ref
    near = agent.datasets[0].features[::7]
    far = agent.game.features(agent.game.sample_initial_states(np.random.default_rng(9), 20))
    features = np.concatenate([near, far])
    _, expected = policy.all_q_values(features)
    got = np.stack([search._cache.variances[_team_q(search._game, q, cache, np.ascontiguousarray(f), True)]
                    for f in features])
    np.testing.assert_array_equal(np.isinf(got), np.isinf(expected))
    assert np.isinf(expected).any() and not np.isinf(expected).all()  # the test decides something here


def test_two_threads_share_one_compiled_search():
    agent = _trained("qcp", "coopnav", iterations=1)
    search = agent._search
    states = agent.game.sample_initial_states(np.random.default_rng(2), 6)
    alone = [[_summary(r) for r in search.run_team(s, agent.policy, np.random.default_rng(i))]
             for i, s in enumerate(states)]
    together = [None] * len(states)

    def work(part):
        for i in part:
            together[i] = [_summary(r) for r in search.run_team(states[i], agent.policy, np.random.default_rng(i))]

    threads = [threading.Thread(target=work, args=(range(k, len(states), 2),)) for k in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert together == alone


def test_the_forward_pass_is_the_network_s_function():
    """The compiled forward pass against float64 numpy (float32 rounding apart), and the same row
    gives the same bits whatever batch it comes in."""
    rng = np.random.default_rng(0)
    sizes = (6, 32, 32, 5)
    E = 3
    weights = tuple(rng.normal(size=(E, i, o)).astype(np.float32) for i, o in zip(sizes[:-1], sizes[1:]))
    biases = tuple(rng.normal(size=(E, 1, o)).astype(np.float32) for o in sizes[1:])
    xs = rng.normal(size=(50, 6)).astype(np.float32)
    out = np.empty((E, 50, 5), dtype=np.float32)
    mlp_members(weights, biases, 0, xs, out)
    h = np.repeat(xs.astype(np.float64)[None], E, axis=0)
    for i, (W, b) in enumerate(zip(weights, biases)):
        h = h @ W.astype(np.float64) + b.astype(np.float64)
        if i < len(weights) - 1:
            h = np.maximum(h, 0.0)
    np.testing.assert_allclose(out, h, rtol=1e-4, atol=1e-4)
    one = np.empty((E - 1, 1, 5), dtype=np.float32)
    mlp_members(weights, biases, 1, xs[17:18], one)
    assert np.array_equal(one[:, 0], out[1:, 17])


def test_ensemble_statistics_are_the_mean_and_the_gap_variance():
    members = np.random.default_rng(1).normal(size=(5, 7, 4))
    mean, var = np.empty((7, 4)), np.empty((7, 4))
    ensemble_stats(members, 1e-6, True, mean, var)
    np.testing.assert_allclose(mean, members.mean(axis=0), rtol=1e-12)
    gap = members - members[:, np.arange(7), mean.argmax(axis=1)][:, :, None]
    np.testing.assert_allclose(var, np.maximum(gap.var(axis=0), 1e-6), rtol=1e-9, atol=1e-12)


def test_subclasses_keep_the_compiled_search_unless_they_change_the_model():
    """A subclass of a built-in game, policy or rule that computes the same model keeps its kernel;
    one that overrides the model (dynamics, a prediction, the admission) gets none, so it runs the
    Python search rather than a kernel that is no longer its own."""
    from qcp_agents.expansion import QCPAdmissible
    from qcp_agents.policies import GMMPolicy, MlpPolicy
    from qcp_envs.scenarios.coop_nav import CoopNavScenario

    class Renamed(CoopNavScenario):
        name = "renamed"

    class Moved(CoopNavScenario):
        def dynamics(self, states, actions):
            return super().dynamics(states, actions)

    assert Renamed().compiled_kernel() is not None and Moved().compiled_kernel() is None

    class MyPolicy(MlpPolicy):
        pass

    class OtherPrediction(MlpPolicy):
        def _predict_team(self, features, variance=True):
            return super()._predict_team(features, variance)

    game = Renamed()
    sizes = (game.n_agents, game.n_features, game.n_actions)
    assert MyPolicy(*sizes, game=game).compiled_kernel() is not None
    assert OtherPrediction(*sizes, game=game).compiled_kernel() is None
    assert GMMPolicy(*sizes, game=game).compiled_kernel() is not None  # GMR per action: its row kernel

    class MyRule(QCPAdmissible):
        name = "mine"

    class Stricter(QCPAdmissible):
        def admissible(self, mean, variance, rng, iteration):
            return super().admissible(mean, variance, rng, iteration)[:1]

    assert MyRule().compiled(3) == QCPAdmissible().compiled(3) and Stricter().compiled(3) is None
    search = CompiledUCTSearch(game, make_agent("qcp", GAMES["coopnav"], seed=0).search_config, MyRule())
    assert search.compiles(MyPolicy(*sizes, game=game))


def test_each_game_s_kernel_is_its_model():
    from qcp_envs import make_model
    from qcp_envs.kernels import check_kernel

    for game in GAMES.values():
        assert check_kernel(make_model(game))



def test_a_kernel_called_with_a_constant_compiles_once_for_its_type():
    """numba types a constant argument (``0``, ``False``), and a counter set to 0 before a loop,
    as a literal, and would compile the callee once for the literal and once for its type (every
    function of the search was compiled twice): a kernel compiles for types only."""
    numba = pytest.importorskip("numba")
    from qcp_envs.kernels import njit

    @njit
    def twice(x, flag):
        return 2 * x if flag else x

    @njit
    def caller(n):  # uses twice, so it is compiled here (numba does not cache a closure)
        total = 0
        for i in range(n):
            total += twice(total + i, True)
        return total + twice(0, False)

    assert caller(3) == 10
    assert twice.signatures == [(numba.int64, numba.boolean)]


def test_trees_of_two_params_classes_of_one_name_go_by_reference_each_as_its_own_type():
    """A game module imported again (or from two folders) makes a second params class of the same
    name: numba prints both struct types alike, and once took the second tree for the first."""
    import typing

    from numba import typeof

    from qcp_agents.compiled_search import Game, Tree, by_reference

    refs = []
    for _ in range(2):
        params_class = typing.NamedTuple("SameNameParams", [("speed", np.ndarray), ("radius", float)])
        game = Game(params_class(np.ones(2), 0.5), 5, 0, 0.05, np.ones(3))
        refs.append(by_reference(Tree.empty(game, 1, 4, 2, 3, 5, 2)))
    assert typeof(refs[0]) != typeof(refs[1])
