"""One UCT core for every planner of the benchmark; planners differ only in their expansion rule.

A search plans for one agent ``j`` from a root state. Teammates act by their current policies,
epsilon-greedy (the paper does not model joint actions), and every transition goes through the
game's pure model, so nothing outside the search is touched. One simulation:

1. descend at most ``horizon`` (H) levels: at each node the rule picks one of the node's
   admissible actions (Q-CP: Eq. 8), teammates' actions are drawn, the model is stepped, and the
   child is the node of the discretised next state (the paper's threshold-xi comparison);
2. evaluate the leaf with ``n_rollouts`` (M) roll-outs of every agent's epsilon-greedy policy,
   run as one batch through the model's batched step, for at most ``rollout_length`` steps;
3. back the discounted return up the path.

Success is absorbing: a terminal state with reward ``r`` is worth ``r / (1 - gamma)``, so no
planner learns to avoid finishing the task because the episode would stop paying.

The search hands back the principal variation (H edges along the most visited actions and
children): the (s, a_j, r, s') tuples from which Q-CP builds its Eq. 1 samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from qcp_envs.core import Scenario, check_positive_int, check_probability


class TeamPolicy(Protocol):
    """What the search needs from the learned policies (see :class:`qcp_agents.policies.QPolicy`)."""

    n_agents: int
    n_actions: int

    def q_values(self, agent: int, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def all_q_values(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def epsilon_greedy(self, features: np.ndarray, rng: np.random.Generator, epsilon: float) -> np.ndarray: ...


@dataclass
class SearchConfig:
    """Parameters of one UCT search. Defaults: the paper's H, M, C and gamma (Sec. IV-A); the rest
    is not given by the paper (see docs/algorithm.md)."""

    horizon: int = 4  # H
    n_simulations: int = 24  # simulations per search
    n_rollouts: int = 3  # M
    rollout_length: int = 8  # roll-out cap
    exploration: float = 0.7  # C in Eq. 8
    gamma: float = 0.8
    epsilon: float = 0.1  # roll-outs: every agent acts epsilon-greedy (the paper's step 2c)
    tree_epsilon: float = 0.0  # in the tree, teammates follow their greedy policy pi^{i-1}
    prior_weight: float = 1.0  # Q-hat(s, a) counts as this many virtual visits of (s, a)
    samples: str = "tried"  # "best": the H principal-variation edges; "tried": every tried action on
    # that path; "tree": every tried action of every node of the tree


    def __post_init__(self) -> None:
        check_positive_int("horizon", self.horizon)
        check_positive_int("n_simulations", self.n_simulations)
        check_positive_int("n_rollouts", self.n_rollouts)
        check_positive_int("rollout_length", self.rollout_length, minimum=0)
        check_probability("gamma", self.gamma)
        if self.gamma >= 1.0:
            raise ValueError(f"gamma must be < 1 (success is valued r / (1 - gamma)), got {self.gamma}")
        check_probability("epsilon", self.epsilon)
        check_probability("tree_epsilon", self.tree_epsilon)
        if not (np.isfinite(self.exploration) and self.exploration >= 0):
            raise ValueError(f"exploration (C) must be a non-negative number, got {self.exploration!r}")
        if self.samples not in ("best", "tried", "tree"):
            raise ValueError(f"samples must be 'best', 'tried' or 'tree', got {self.samples!r}")
        if not (np.isfinite(self.prior_weight) and self.prior_weight >= 0):
            raise ValueError(f"prior_weight must be a non-negative number, got {self.prior_weight!r}")


class SearchNode:
    """A state of the tree for one agent: its admissible actions and their statistics."""

    __slots__ = ("state", "features", "key", "admissible", "prior", "team_q", "counts", "value_sums",
                 "children", "reward", "terminal", "visits", "__weakref__")

    def __init__(self, state, features, key, reward, terminal):
        self.state = state
        self.features = features
        self.key = key
        self.reward = reward  # reward received on entering this node
        self.terminal = terminal
        self.visits = 0
        self.admissible: np.ndarray | None = None  # indices of admissible actions
        self.prior: np.ndarray | None = None  # Q-hat(s, .) of the searching agent
        self.team_q: np.ndarray | None = None  # (n_agents, A) Q-hat of every agent, for teammates' moves
        self.counts: np.ndarray | None = None
        self.value_sums: np.ndarray | None = None
        self.children: dict[int, dict[bytes, SearchNode]] = {}

    def values(self, prior_weight: float) -> np.ndarray:
        """Q of each action: Q-hat as ``prior_weight`` virtual visits, refined by backed-up returns."""
        return (prior_weight * self.prior + self.value_sums) / np.maximum(prior_weight + self.counts, 1e-12)


def ucb_scores(values: np.ndarray, counts: np.ndarray, exploration: float) -> np.ndarray:
    """Eq. 8: ``value + C * sqrt(log(sum counts) / count)``; untried actions score +inf."""
    total = counts.sum()
    with np.errstate(divide="ignore", invalid="ignore"):
        bonus = exploration * np.sqrt(math.log(max(total, 1.0)) / counts)
    return np.where(counts > 0, values + bonus, np.inf)


class ExpansionRule:
    """Which actions of a new node the search may try, and how it picks among them.

    Subclasses override :meth:`admissible` (and :meth:`select` for a non-UCB rule). ``iteration``
    is the planner's iteration number (1-based), for rules whose threshold grows with it.
    """

    name = "rule"

    def admissible(self, mean: np.ndarray, variance: np.ndarray, rng: np.random.Generator, iteration: int) -> np.ndarray:
        raise NotImplementedError

    def select(self, node: SearchNode, config: SearchConfig, rng: np.random.Generator) -> int:
        """Eq. 8 over the admissible actions; among untried ones, the highest Q-hat first."""
        a = node.admissible
        scores = ucb_scores(node.values(config.prior_weight)[a], node.counts[a], config.exploration)
        best = np.flatnonzero(scores == scores.max())
        if len(best) > 1:
            prior = node.prior[a][best]
            best = best[prior == prior.max()]
        return int(a[best[rng.integers(len(best))] if len(best) > 1 else best[0]])

    def describe(self) -> dict:
        return {"rule": self.name}


class AllActions(ExpansionRule):
    """vanilla-UCT: every action of the agent is expanded at every node."""

    name = "vanilla-uct"

    def admissible(self, mean, variance, rng, iteration):
        return np.arange(len(mean))


class OneRandomAction(ExpansionRule):
    """random-UCT: one action, drawn uniformly, is expanded at each node."""

    name = "random-uct"

    def admissible(self, mean, variance, rng, iteration):
        return np.array([rng.integers(len(mean))])


class QCPAdmissible(ExpansionRule):
    """Q-CP's rule (Sec. III-B, step 2a): an action is admissible when

        Q-hat(s, a) >= lambda_i * max_a' Q-hat(s, a') - delta_a,   delta_a = |z| * sigma(Q | s, a), z ~ N(0, 1),

    i.e. delta is a half-normal draw whose variance is the predictive variance, so uncertain actions
    get a wider margin. Each other action is admitted with probability ``eps_admissible``; the
    greedy action always is, so the set is never empty. With ``threshold="range"`` the bar is
    ``max - (1 - lambda_i) (max - min)`` over the node's actions instead of ``lambda_i max``: the
    same when the worst action is worth 0, and independent of the reward's offset and scale. ``lambda_i = min(lambda_max,
    lambda_0 + lambda_growth * (i - 1))`` grows with the iteration ``i``.
    """

    name = "qcp"

    def __init__(self, lambda_0: float = 0.5, lambda_growth: float = 0.01, lambda_max: float = 1.0,
                 eps_admissible: float = 0.3, threshold: str = "max") -> None:
        if threshold not in ("max", "range"):
            raise ValueError(f"threshold must be 'max' (the paper's lambda * max) or 'range', got {threshold!r}")
        self.threshold = threshold
        self.lambda_0 = check_probability("lambda_0", lambda_0)
        if not (np.isfinite(lambda_growth) and lambda_growth >= 0):
            raise ValueError(f"lambda_growth must be a non-negative number, got {lambda_growth!r}")
        self.lambda_growth = float(lambda_growth)
        self.lambda_max = check_probability("lambda_max", lambda_max)
        self.eps_admissible = check_probability("eps_admissible", eps_admissible)

    def threshold_multiplier(self, iteration: int) -> float:
        return min(self.lambda_max, self.lambda_0 + self.lambda_growth * max(iteration - 1, 0))

    def admissible(self, mean, variance, rng, iteration):
        lam = self.threshold_multiplier(iteration)
        delta = np.abs(rng.standard_normal(len(mean))) * np.sqrt(np.maximum(variance, 0.0))
        top = mean.max()
        if self.threshold == "range":  # lambda of the way from the node's worst action to its best
            bar = top - (1.0 - lam) * (top - mean.min())
        else:  # the paper's lambda * max
            bar = lam * top
        allowed = mean >= bar - delta
        allowed |= rng.random(len(mean)) < self.eps_admissible
        allowed[int(np.argmax(mean))] = True
        return np.flatnonzero(allowed)

    def describe(self) -> dict:
        return {"rule": self.name, "lambda_0": self.lambda_0, "lambda_growth": self.lambda_growth,
                "lambda_max": self.lambda_max, "eps_admissible": self.eps_admissible, "threshold": self.threshold}


class EpsilonGreedySearch(ExpansionRule):
    """TD-search (Silver, Sutton and Mueller 2012): every action is a candidate, but the simulation
    policy is epsilon-greedy on the value estimate, with no upper confidence bound."""

    name = "td-search"

    def __init__(self, epsilon: float = 0.1) -> None:
        self.epsilon = check_probability("epsilon", epsilon)

    def admissible(self, mean, variance, rng, iteration):
        return np.arange(len(mean))

    def select(self, node, config, rng):
        if rng.random() < self.epsilon:
            return int(node.admissible[rng.integers(len(node.admissible))])
        values = node.values(config.prior_weight)[node.admissible]
        best = np.flatnonzero(values == values.max())
        return int(node.admissible[best[rng.integers(len(best))] if len(best) > 1 else best[0]])

    def describe(self) -> dict:
        return {"rule": self.name, "epsilon": self.epsilon}


@dataclass
class Edge:
    """One step of the principal variation: from ``features`` the agent took ``action`` and the
    team reached ``next_features`` with ``reward``."""

    features: np.ndarray
    action: int
    reward: float
    next_features: np.ndarray
    next_terminal: bool
    value: float  # the search's estimate of Q(s, a): Q-hat prior refined by the backed-up returns


@dataclass
class SearchResult:
    principal_variation: list[Edge]  # the H edges along the most visited actions and children
    samples: list[Edge]  # the edges to learn from (``SearchConfig.samples``)
    new_nodes: list[bytes] = field(default_factory=list)  # keys of the nodes this search created
    simulator_steps: int = 0
    root_action: int = 0  # the action the search recommends at the root


class UCTSearch:
    """UCT for one agent with a pluggable :class:`ExpansionRule` (see the module docstring)."""

    def __init__(self, model: Scenario, config: SearchConfig, rule: ExpansionRule) -> None:
        self.model = model
        self.config = config
        self.rule = rule
        self._terminal_scale = 1.0 / (1.0 - config.gamma)

    def run(self, root_state: np.ndarray, agent: int, policy: TeamPolicy, rng: np.random.Generator,
            iteration: int = 1) -> SearchResult:
        self._agent, self._policy, self._rng, self._iteration = agent, policy, rng, iteration
        self._new_nodes: list[bytes] = []
        self._steps = 0
        root_state = np.asarray(root_state, dtype=np.float64)
        root = self._make_node(root_state, self.model.features(root_state[None])[0], reward=0.0, terminal=False)
        for _ in range(self.config.n_simulations):
            self._simulate(root)
        pv, samples = self._principal_variation(root)
        if self.config.samples == "tree":
            samples = self._tree_edges(root)
        result = SearchResult(pv, samples, self._new_nodes, self._steps,
                              pv[0].action if pv else int(root.admissible[0]))
        self._policy = None  # the tree is freed with the last reference to root
        return result

    # -------------------------------------------------------------- tree
    def _make_node(self, state: np.ndarray, features: np.ndarray, reward: float, terminal: bool) -> SearchNode:
        key = self.model.feature_keys(features).tobytes()
        node = SearchNode(state, features, key, reward, terminal)
        self._new_nodes.append(key)
        if not terminal:
            mean, var = self._policy.all_q_values(features[None])  # (1, n, A) each
            node.team_q = mean[0]
            node.prior = mean[0, self._agent]
            node.admissible = np.asarray(
                self.rule.admissible(node.prior, var[0, self._agent], self._rng, self._iteration), dtype=np.int64
            )
            node.counts = np.zeros(self._policy.n_actions)
            node.value_sums = np.zeros(self._policy.n_actions)
        return node

    def _team_action(self, node: SearchNode, own_action: int) -> np.ndarray:
        """Teammates act by their policies, greedy on their Q-hat (cached on the node; ties to the
        lowest index), epsilon-greedy with ``tree_epsilon``."""
        joint = node.team_q.argmax(axis=1)
        if self.config.tree_epsilon == 0.0:
            joint[self._agent] = own_action
            return joint
        explore = self._rng.random(len(joint)) < self.config.tree_epsilon
        if explore.any():
            joint = np.where(explore, self._rng.integers(0, self._policy.n_actions, len(joint)), joint)
        joint[self._agent] = own_action
        return joint

    def _simulate(self, root: SearchNode) -> None:
        cfg = self.config
        path: list[tuple[SearchNode, int, SearchNode]] = []
        node = root
        node.visits += 1
        for _ in range(cfg.horizon):
            if node.terminal:
                break
            action = self.rule.select(node, cfg, self._rng)
            joint = self._team_action(node, action)
            step = self.model.step_batch(node.state[None], joint[None], self._rng)
            self._steps += 1
            next_state = step.states[0]
            features = self.model.features(step.states)[0]
            key = self.model.feature_keys(features).tobytes()
            children = node.children.setdefault(action, {})
            child = children.get(key)
            if child is None:
                child = self._make_node(next_state, features, float(step.rewards[0]), bool(step.terminated[0]))
                children[key] = child
            child.visits += 1
            path.append((node, action, child))
            node = child
        ret = node.reward * self._terminal_scale if node.terminal else self._rollout_value(node.state)
        for parent, action, child in reversed(path):
            ret = child.reward + cfg.gamma * ret
            parent.counts[action] += 1
            parent.value_sums[action] += ret

    def _rollout_value(self, state: np.ndarray) -> float:
        """Mean discounted return of M epsilon-greedy team roll-outs from ``state``, as one batch."""
        cfg = self.config
        if cfg.rollout_length == 0:
            return float(self._policy.all_q_values(self.model.features(state[None]))[0][0, self._agent].max())
        states = np.repeat(state[None], cfg.n_rollouts, axis=0)
        total = np.zeros(cfg.n_rollouts)
        alive = np.ones(cfg.n_rollouts, dtype=bool)
        discount = 1.0
        for _ in range(cfg.rollout_length):
            idx = np.flatnonzero(alive)
            actions = self._policy.epsilon_greedy(self.model.features(states[idx]), self._rng, cfg.epsilon)
            step = self.model.step_batch(states[idx], actions, self._rng)
            self._steps += len(idx)
            value = np.where(step.terminated, step.rewards * self._terminal_scale, step.rewards)
            total[idx] += discount * value
            states[idx] = step.states
            alive[idx[step.terminated]] = False
            discount *= cfg.gamma
            if not alive.any():
                break
        return float(total.mean())

    def _tree_edges(self, root: SearchNode) -> list[Edge]:
        """Every tried (node, action) of the tree, each with its most visited outcome."""
        edges: list[Edge] = []
        stack = [root]
        while stack:
            node = stack.pop()
            if node.terminal or node.counts is None:
                continue
            values = node.values(self.config.prior_weight)
            for action, children in node.children.items():
                child = max(children.values(), key=lambda c: c.visits)
                edges.append(Edge(node.features, action, child.reward, child.features, child.terminal,
                                  float(values[action])))
                stack.extend(children.values())
        return edges

    def _principal_variation(self, root: SearchNode) -> tuple[list[Edge], list[Edge]]:
        """The most visited path (ties: higher value) and the sample edges along it."""
        pv: list[Edge] = []
        samples: list[Edge] = []
        node = root
        for _ in range(self.config.horizon):
            if node.terminal or node.counts is None or node.counts.sum() == 0:
                break
            a = node.admissible
            counts = node.counts[a]
            best = np.flatnonzero(counts == counts.max())
            if len(best) > 1:
                values = node.values(self.config.prior_weight)[a][best]
                best = best[values == values.max()]
            best_action = int(a[best[0]])
            tried = [int(x) for x in a if node.counts[x] > 0] if self.config.samples == "tried" else [best_action]
            values = node.values(self.config.prior_weight)
            for action in tried:
                child = max(node.children[action].values(), key=lambda c: c.visits)
                edge = Edge(node.features, action, child.reward, child.features, child.terminal,
                            float(values[action]))
                samples.append(edge)
                if action == best_action:
                    pv.append(edge)
                    next_node = child
            node = next_node
        return pv, samples
