"""The expansion rules (qcp_agents/expansion.py): Eq. 8's selection, Q-CP's admission bar, the
baselines' rules, and what each rule makes the search expand."""

from __future__ import annotations

import numpy as np
import pytest

import qcp_envs  # noqa: F401  (registers the games)
from baselines import make_agent
from qcp_agents.expansion import AllActions, OneRandomAction, QCPAdmissible, ucb_scores
from qcp_agents.uct import SearchConfig, SearchNode, UCTSearch

SMALL = dict(policy_steps=2, n_simulations=4, rollout={"length": 2})


def test_ucb_scores_follow_eq_8():
    values = np.array([0.5, 0.2, 0.9])
    counts = np.array([4.0, 1.0, 0.0])
    scores = ucb_scores(values, counts, 0.7)
    assert scores[2] == np.inf
    assert np.isclose(scores[0], 0.5 + 0.7 * np.sqrt(np.log(5) / 4))
    assert np.isclose(scores[1], 0.2 + 0.7 * np.sqrt(np.log(5) / 1))
    # the rules' selection is Eq. 8 on the node's values (Q-hat as a virtual visit, refined by returns)
    rng = np.random.default_rng(0)
    config = SearchConfig()
    for _ in range(200):
        node = SearchNode(None, None, b"", 0.0, False, 0)
        node.prior, node.admissible = rng.normal(size=5), np.sort(rng.choice(5, rng.integers(1, 6), replace=False))
        node.counts = rng.integers(1, 6, 5).astype(float)
        node.value_sums = node.counts * rng.normal(size=5)
        a = node.admissible
        scores = ucb_scores(node.values()[a], node.counts[a], config.exploration)
        assert AllActions().select(node, config, rng) == node.admissible[np.argmax(scores)]


def test_selection_breaks_ties_by_q_hat_then_at_random():
    node = SearchNode(None, None, b"", 0.0, False, 0)
    node.admissible = np.array([0, 2, 3])
    node.counts = np.zeros(4)  # untried: every admissible action scores +inf
    node.value_sums = np.zeros(4)
    node.prior = np.array([0.1, 9.0, 0.5, 0.5])  # action 1 is not admissible
    rng = np.random.default_rng(0)
    picks = {AllActions().select(node, SearchConfig(), rng) for _ in range(50)}
    assert picks == {2, 3}


def test_qcp_admissible_rule():
    rng = np.random.default_rng(0)
    rule = QCPAdmissible(lambda_0=0.5, lambda_growth=0.1, lambda_max=0.9, eps_admissible=0.0,
                         lambda_schedule="linear")
    mean = np.array([1.0, 0.6, 0.4, 0.0, 0.55])
    zero_var = np.zeros(5)
    assert list(rule.admissible(mean, zero_var, rng, iteration=1)) == [0, 1, 4]
    assert rule.threshold_multiplier(3) == pytest.approx(0.7) and rule.threshold_multiplier(50) == 0.9
    quadratic = QCPAdmissible(lambda_0=0.5, eps_admissible=0.0)  # the default schedule: 1 - 0.5 / i^2
    assert [quadratic.threshold_multiplier(i) for i in (1, 2, 4, 50)] == pytest.approx([0.5, 0.875, 0.96875, 0.9998])
    assert list(quadratic.admissible(mean, zero_var, rng, iteration=2)) == [0]
    harmonic = QCPAdmissible(lambda_0=0.5, eps_admissible=0.0, lambda_schedule="harmonic")  # 1 - 0.5 / i
    assert [harmonic.threshold_multiplier(i) for i in (1, 2, 4, 50)] == pytest.approx([0.5, 0.75, 0.875, 0.99])
    assert list(harmonic.admissible(mean, zero_var, rng, iteration=1)) == [0, 1, 4]
    assert list(harmonic.admissible(mean, zero_var, rng, iteration=2)) == [0]
    with pytest.raises(ValueError, match="lambda_schedule"):
        QCPAdmissible(lambda_schedule="cosine")
    assert list(rule.admissible(mean, zero_var, rng, iteration=3)) == [0]
    # uncertainty widens the margin: with a large variance every action gets in sometimes
    wide = np.mean([len(rule.admissible(mean, np.full(5, 4.0), rng, 3)) for _ in range(200)])
    assert wide > 2.5
    # random admission at rate eps_admissible, and never empty: each other action with that
    # probability ("each"), or with that probability one of them ("one")
    rule = QCPAdmissible(lambda_0=1.0, lambda_growth=0.0, eps_admissible=0.3, random_admission="each")
    sizes = [len(rule.admissible(mean, zero_var, rng, 1)) for _ in range(2000)]
    assert min(sizes) >= 1
    assert abs((np.mean(sizes) - 1) / 4 - 0.3) < 0.03
    rule = QCPAdmissible(lambda_0=1.0, lambda_growth=0.0, eps_admissible=0.3, random_admission="one")
    sizes = np.array([len(rule.admissible(mean, zero_var, rng, 1)) for _ in range(2000)])
    assert set(sizes) == {1, 2} and abs(np.mean(sizes == 2) - 0.3) < 0.03
    with pytest.raises(ValueError, match="random_admission"):
        QCPAdmissible(random_admission="some")
    negative = -np.array([3.0, 1.0, 2.0])
    assert 1 in QCPAdmissible(eps_admissible=0.0).admissible(negative, np.zeros(3), rng, 1)


def test_delta_read_as_the_variance_itself():
    """``delta="variance"``: the margin is sigma^2 (deterministic), so a variance below 1 widens the
    bar less than the half-normal draw |z| sigma would on average."""
    mean = np.array([1.0, 0.6, 0.4, 0.0, 0.55])
    rule = QCPAdmissible(lambda_0=0.5, lambda_growth=0.0, eps_admissible=0.0, lambda_schedule="linear",
                         delta="variance")
    rng = np.random.default_rng(0)
    # bar 0.5: action 2 (0.4) gets in when its margin reaches 0.1 = sigma^2, and then always
    assert list(rule.admissible(mean, np.full(5, 0.09), rng, 1)) == [0, 1, 4]
    assert list(rule.admissible(mean, np.full(5, 0.11), rng, 1)) == [0, 1, 2, 4]
    # sigma^2 = 0.04 < sigma = 0.2: the half-normal draw admits action 2 often, the variance never
    half = QCPAdmissible(lambda_0=0.5, lambda_growth=0.0, eps_admissible=0.0, lambda_schedule="linear")
    var = np.full(5, 0.04)
    assert np.mean([2 in half.admissible(mean, var, rng, 1) for _ in range(500)]) > 0.5
    assert not any(2 in rule.admissible(mean, var, rng, 1) for _ in range(50))
    assert rule.describe()["delta"] == "variance" and half.describe()["delta"] == "half-normal"
    with pytest.raises(ValueError, match="delta must be one of 'half-normal' .*'variance' .*got 'sd'"):
        QCPAdmissible(delta="sd")


def test_range_threshold_is_scale_and_offset_free():
    rng = np.random.default_rng(0)
    rule = QCPAdmissible(lambda_0=0.5, lambda_growth=0.0, eps_admissible=0.0, threshold="range")
    mean = np.array([1.0, 0.6, 0.4, 0.0, 0.55])
    assert list(rule.admissible(mean, np.zeros(5), rng, 1)) == [0, 1, 4]  # same as "max" when min is 0
    shifted = 10.0 + 3.0 * mean  # the same preferences on another reward scale
    assert list(rule.admissible(shifted, np.zeros(5), rng, 1)) == [0, 1, 4]
    literal = QCPAdmissible(lambda_0=0.5, lambda_growth=0.0, eps_admissible=0.0, threshold="max")
    assert len(literal.admissible(shifted, np.zeros(5), rng, 1)) == 5  # lambda * max admits everything
    with pytest.raises(ValueError, match="threshold"):
        QCPAdmissible(threshold="median")


def test_other_rules():
    rng = np.random.default_rng(0)
    assert list(AllActions().admissible(np.zeros(5), np.zeros(5), rng, 1)) == [0, 1, 2, 3, 4]
    picks = [OneRandomAction().admissible(np.zeros(5), np.zeros(5), rng, 1) for _ in range(500)]
    assert all(len(p) == 1 for p in picks) and len({int(p[0]) for p in picks}) == 5


# ---------------------------------------------------------------- what each rule makes the search expand
def _expansions(name: str, **overrides) -> list[tuple[int, int, int]]:
    """(admissible actions, distinct successors by the end of the search, successors generated by the
    expansion's one model call) of every node expanded by one search of ``name`` from a CoopNav-3
    start; checks that the search's count is the sum of the nodes' distinct successors."""
    agent = make_agent(name, "qcp/CoopNav-3-v0", seed=0, n_simulations=12, **overrides)
    calls, seen = [], []
    search = UCTSearch(agent.game, agent.search_config, agent.rule)  # the Python reference, spied on
    step_batch = search.model.step_batch

    def spy_step(states, actions, rng):
        calls.append(len(states))
        return step_batch(states, actions, rng)

    def spy_expand(call, trees, nodes, horizon=()):
        calls.clear()
        values = UCTSearch._expand(search, call, trees, nodes, horizon)
        seen.extend((node, calls[0]) for node in nodes)  # one search: one node per expansion
        return values

    search.model.step_batch, search._expand = spy_step, spy_expand
    state = agent.game.initial_state(np.random.default_rng(3))
    result = search.run(state, 0, agent.policy, np.random.default_rng(0))
    search.model.step_batch = step_batch
    seen = [(len(node.admissible), len(node.successors), generated) for node, generated in seen]
    assert result.nodes_expanded == len(seen) and result.expanded_states == sum(s[1] for s in seen)
    return seen


def test_each_rule_expands_its_admissible_actions_in_one_model_call():
    assert isinstance(make_agent("random-uct", "qcp/CoopNav-3-v0", **SMALL).rule, OneRandomAction)
    assert isinstance(make_agent("vanilla-uct", "qcp/CoopNav-3-v0", **SMALL).rule, AllActions)
    vanilla = _expansions("vanilla-uct")
    assert len(vanilla) == 12  # one expansion per simulation (no terminal state in reach)
    assert all(adm == 5 and generated == 5 and 1 <= distinct <= 5 for adm, distinct, generated in vanilla)
    assert all(adm == 1 and generated == 1 for adm, _, generated in _expansions("random-uct"))
    assert all(adm == 5 for adm, _, _ in _expansions("td-search"))


def test_pruning_saves_expanded_states_and_simulator_steps():
    """With a Q-hat that prefers one action everywhere, Q-CP (eps_A = 0) expands that action only
    (one successor per node, a few more from redrawn slips): far fewer expanded states and
    simulator steps than vanilla-UCT on the same budget."""
    from qcp_agents.q_functions import QFunction

    class Prefers(QFunction):  # Q-hat(s, a) = 1 for "right", 0 otherwise, every state
        def _predict(self, x):
            mean = np.zeros((len(x), self.n_actions))
            mean[:, 3] = 1.0
            return mean, np.full(mean.shape, 1e-6)

    def search(name, **kw):
        agent = make_agent(name, "qcp/CoopNav-3-v0", seed=0, n_simulations=12, policy_kwargs={"inputs": "state"}, **kw)
        for q in agent.policy.q_functions:
            q.__class__, q.n_samples_fitted = Prefers, 1
        state = agent.game.initial_state(np.random.default_rng(3))
        return agent._search.run(state, 0, agent.policy, np.random.default_rng(0), iteration=5)

    qcp, vanilla = search("qcp", eps_admissible=0.0), search("vanilla-uct")
    assert qcp.root_action == 3 and qcp.expanded_states <= qcp.nodes_expanded + 3
    assert qcp.expanded_states < 0.4 * vanilla.expanded_states
    assert qcp.simulator_steps < 0.5 * vanilla.simulator_steps
