"""One UCT core for every planner of the benchmark; planners differ only in their expansion rule.

A search plans for one agent ``j`` from a root state. Teammates act by their current policies
(the paper does not model joint actions), and every transition goes through the game's pure
model, so nothing outside the search is touched. The tree grows the way the paper counts it
("vanilla-UCT expands every possible action", "random-UCT expands only one random action"):

* **expansion**: a node, when first reached, asks the rule for its *admissible* actions and
  generates their successors in one batched model call (teammates greedy, slips drawn); each
  successor is evaluated at once by ``n_rollouts`` (M) roll-outs of every agent's epsilon-greedy
  policy, all admissible actions' roll-outs as one batch. These successors are the node's
  *expanded states*: what the explored-states count counts and what pruning saves, in states and
  in simulator steps alike;
* **one simulation** descends from the root through expanded nodes, picking one admissible action
  per node with the rule's selection (Q-CP: Eq. 8) and drawing that action's outcome again from
  the model (a new outcome is a new child), until it reaches a node not yet expanded (it is
  expanded, and its best action's value is its value) or the horizon H (the leaf is valued by
  M roll-outs); the discounted return is backed up the path.

Success is absorbing: a terminal state with reward ``r`` is worth ``r / (1 - gamma)``, so no
planner learns to avoid finishing the task because the episode would stop paying.

The search hands back the principal variation (the most visited actions and outcomes) and the
(s, a_j, r, s') edges from which Q-CP builds its Eq. 1 samples.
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

    horizon: int = 4  # H: nodes deeper than this are not expanded (roll-outs value them)
    n_simulations: int = 24  # descents per search, each expanding at most one node
    n_rollouts: int = 3  # M, per expanded successor
    rollout_length: int = 8  # roll-out cap (0: value a leaf by max_a Q-hat instead)
    exploration: float = 0.7  # C in Eq. 8
    gamma: float = 0.8
    epsilon: float = 0.1  # roll-outs: every agent acts epsilon-greedy (the paper's step 2c)
    tree_epsilon: float = 0.0  # in the tree, teammates follow their greedy policy pi^{i-1}
    prior_weight: float = 1.0  # Q-hat(s, a) counts as this many virtual visits of (s, a)
    samples: str = "tried"  # "best": the principal-variation edges; "tried": every expanded action of
    # the principal variation's nodes; "tree": every expanded action of every expanded node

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
    """A state of the tree for one agent: once expanded, its admissible actions, their statistics
    and their successors (``children[action]``: outcome key -> node)."""

    __slots__ = ("state", "features", "key", "admissible", "prior", "team_q", "counts", "value_sums",
                 "children", "successors", "reward", "terminal", "visits", "depth", "__weakref__")

    def __init__(self, state, features, key, reward, terminal, depth):
        self.state = state
        self.features = features
        self.key = key
        self.reward = reward  # reward received on entering this node
        self.terminal = terminal
        self.depth = depth
        self.visits = 0
        self.admissible: np.ndarray | None = None  # indices of admissible actions; None until expanded
        self.prior: np.ndarray | None = None  # Q-hat(s, .) of the searching agent
        self.team_q: np.ndarray | None = None  # (n_agents, A) Q-hat of every agent, for teammates' moves
        self.counts: np.ndarray | None = None
        self.value_sums: np.ndarray | None = None
        self.children: dict[int, dict[bytes, SearchNode]] = {}
        self.successors: set[bytes] = set()  # distinct successor states, over all its actions

    @property
    def expanded(self) -> bool:
        return self.admissible is not None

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

        Q-hat(s, a) >= bar_i(s) - delta_a,   delta_a = |z| * sigma(Q | s, a), z ~ N(0, 1),

    i.e. delta is a half-normal draw whose variance is the predictive variance, so uncertain actions
    get a wider margin. The paper adds that "an action can be randomly determined to be admissible
    with eps_A probability", which reads two ways: ``random_admission="one"`` (default), with
    probability ``eps_admissible`` one uniformly drawn inadmissible action joins the set;
    ``"each"``, every inadmissible action joins with that probability (docs/algorithm.md measures
    both). The greedy action always is admissible, so the set is never empty.

    The bar: with ``threshold="range"`` (default) ``bar = max - (1 - lambda_i) (max - min)`` over the
    node's actions, lambda of the way from the worst action to the best: independent of the
    reward's offset and scale. ``threshold="max"`` is the paper's literal ``lambda_i * max_a Q-hat``,
    which admits everything while the values are positive and differ by a few percent, and
    over-prunes when they are negative (the two agree when the worst action is worth 0).

    lambda starts at ``lambda_0`` and grows with the iteration ``i`` towards ``lambda_max``:
    ``lambda_schedule="harmonic"`` (default) ``lambda_max - (lambda_max - lambda_0) / i``
    (0.5, 0.75, 0.83, ... 0.99 at i = 49), ``"quadratic"`` the same with ``i**2`` (0.5, 0.875,
    0.94, ...), ``"linear"`` ``min(lambda_max, lambda_0 + lambda_growth * (i - 1))``. The measured
    effect of each is in docs/algorithm.md.
    """

    name = "qcp"
    THRESHOLDS = ("range", "max")
    SCHEDULES = ("harmonic", "quadratic", "linear")
    RANDOM_ADMISSIONS = ("one", "each")

    def __init__(self, lambda_0: float = 0.5, lambda_growth: float = 0.01, lambda_max: float = 1.0,
                 eps_admissible: float = 0.3, threshold: str = "range", lambda_schedule: str = "harmonic",
                 random_admission: str = "one") -> None:
        if random_admission not in self.RANDOM_ADMISSIONS:
            raise ValueError(f"random_admission must be 'one' (with probability eps_admissible one random action "
                             f"joins) or 'each' (every action joins with that probability), got {random_admission!r}")
        self.random_admission = random_admission
        if threshold not in self.THRESHOLDS:
            raise ValueError(f"threshold must be 'range' (lambda along the node's [min, max] of Q-hat) or 'max' "
                             f"(the paper's lambda * max), got {threshold!r}")
        if lambda_schedule not in self.SCHEDULES:
            raise ValueError(f"lambda_schedule must be one of {self.SCHEDULES}, got {lambda_schedule!r}")
        self.threshold = threshold
        self.lambda_schedule = lambda_schedule
        self.lambda_0 = check_probability("lambda_0", lambda_0)
        if not (np.isfinite(lambda_growth) and lambda_growth >= 0):
            raise ValueError(f"lambda_growth must be a non-negative number, got {lambda_growth!r}")
        self.lambda_growth = float(lambda_growth)
        self.lambda_max = check_probability("lambda_max", lambda_max)
        self.eps_admissible = check_probability("eps_admissible", eps_admissible)

    def threshold_multiplier(self, iteration: int) -> float:
        i = max(int(iteration), 1)
        if self.lambda_schedule in ("harmonic", "quadratic"):
            power = 1 if self.lambda_schedule == "harmonic" else 2
            return max(self.lambda_0, self.lambda_max - (self.lambda_max - self.lambda_0) / i**power)
        return min(self.lambda_max, self.lambda_0 + self.lambda_growth * (i - 1))

    def admissible(self, mean, variance, rng, iteration):
        lam = self.threshold_multiplier(iteration)
        delta = np.abs(rng.standard_normal(len(mean))) * np.sqrt(np.maximum(variance, 0.0))
        top = mean.max()
        if self.threshold == "range":  # lambda of the way from the node's worst action to its best
            bar = top - (1.0 - lam) * (top - mean.min())
        else:  # the paper's lambda * max
            bar = lam * top
        allowed = mean >= bar - delta
        allowed[int(np.argmax(mean))] = True
        if self.random_admission == "each":
            allowed |= rng.random(len(mean)) < self.eps_admissible
        elif rng.random() < self.eps_admissible and not allowed.all():
            allowed[rng.choice(np.flatnonzero(~allowed))] = True
        return np.flatnonzero(allowed)

    def describe(self) -> dict:
        return {"rule": self.name, "lambda_0": self.lambda_0, "lambda_schedule": self.lambda_schedule,
                "lambda_growth": self.lambda_growth, "lambda_max": self.lambda_max,
                "eps_admissible": self.eps_admissible, "random_admission": self.random_admission,
                "threshold": self.threshold}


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
    """One expanded action: from ``features`` the agent took ``action`` and the team reached
    ``next_features`` with ``reward``."""

    features: np.ndarray
    action: int
    reward: float
    next_features: np.ndarray
    next_terminal: bool
    value: float  # the search's estimate of Q(s, a): Q-hat prior refined by the backed-up returns


@dataclass
class SearchResult:
    principal_variation: list[Edge]  # the edges along the most visited actions and outcomes
    samples: list[Edge]  # the edges to learn from (``SearchConfig.samples``)
    expanded_states: int = 0  # the paper's count: each expanded node's distinct successor states, summed
    expanded_keys: list[bytes] = field(default_factory=list)  # the keys of those successors
    simulator_steps: int = 0  # model transitions: expansions, outcome draws and roll-outs
    nodes_expanded: int = 0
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
        self._expanded_keys: list[bytes] = []
        self._steps = 0
        self._expansions = 0
        root_state = np.asarray(root_state, dtype=np.float64)
        root = self._new_node(root_state, self.model.features(root_state[None])[0], None, 0.0, False, 0)
        for _ in range(self.config.n_simulations):
            self._simulate(root)
        pv, samples = self._principal_variation(root)
        if self.config.samples == "tree":
            samples = self._tree_edges(root)
        result = SearchResult(pv, samples, len(self._expanded_keys), self._expanded_keys, self._steps,
                              self._expansions, self._best_action(root))
        self._policy = None  # the tree is freed with the last reference to root
        return result

    # -------------------------------------------------------------- tree
    def _new_node(self, state, features, key, reward, terminal, depth) -> SearchNode:
        if key is None:
            key = self.model.feature_keys(features).tobytes()
        return SearchNode(state, features, key, reward, terminal, depth)

    def _teammates(self, node: SearchNode, rows: int) -> np.ndarray:
        """Joint actions ``(rows, n_agents)`` of the teammates at ``node``: greedy on their Q-hat
        (ties to the lowest index), epsilon-greedy with ``tree_epsilon``; the searching agent's
        column is left for the caller."""
        joint = np.repeat(node.team_q.argmax(axis=1)[None], rows, axis=0)
        if self.config.tree_epsilon > 0.0:
            explore = self._rng.random(joint.shape) < self.config.tree_epsilon
            if explore.any():
                joint = np.where(explore, self._rng.integers(0, self._policy.n_actions, joint.shape), joint)
        return joint

    def _expand(self, node: SearchNode) -> float:
        """Admit the rule's actions at ``node``, generate their successors in one batched model call
        and value each by M roll-outs (one batch); returns the node's value (its best action's)."""
        cfg = self.config
        mean, var = self._policy.all_q_values(node.features[None])  # (1, n, A) each
        node.team_q = mean[0]
        node.prior = mean[0, self._agent]
        adm = np.asarray(self.rule.admissible(node.prior, var[0, self._agent], self._rng, self._iteration),
                         dtype=np.int64)
        node.counts = np.zeros(self._policy.n_actions)
        node.value_sums = np.zeros(self._policy.n_actions)
        joint = self._teammates(node, len(adm))
        joint[:, self._agent] = adm
        step = self.model.step_batch(np.repeat(node.state[None], len(adm), axis=0), joint, self._rng)
        features = self.model.features(step.states)
        keys = self.model.feature_keys(features)
        self._steps += len(adm)
        self._expansions += 1
        returns = np.where(step.terminated, step.rewards * self._terminal_scale, step.rewards)
        alive = ~step.terminated
        if alive.any():
            returns[alive] += cfg.gamma * self._leaf_values(step.states[alive], features[alive])
        for k, action in enumerate(adm.tolist()):
            key = keys[k].tobytes()
            if key not in node.successors:
                node.successors.add(key)
                self._expanded_keys.append(key)
            child = self._new_node(step.states[k], features[k], key, float(step.rewards[k]),
                                   bool(step.terminated[k]), node.depth + 1)
            child.visits = 1
            node.children[action] = {key: child}
            node.counts[action] = 1.0
            node.value_sums[action] = returns[k]
        node.admissible = adm  # set last: the node counts as expanded once its children exist
        return float(node.values(cfg.prior_weight)[adm].max())

    def _outcome(self, node: SearchNode, action: int) -> SearchNode:
        """Draw the outcome of ``action`` at ``node`` again (slips, exploring teammates); a new
        outcome becomes a new child."""
        joint = self._teammates(node, 1)
        joint[0, self._agent] = action
        step = self.model.step_batch(node.state[None], joint, self._rng)
        self._steps += 1
        features = self.model.features(step.states)
        key = self.model.feature_keys(features)[0].tobytes()
        children = node.children[action]
        child = children.get(key)
        if child is None:
            if key not in node.successors:
                node.successors.add(key)
                self._expanded_keys.append(key)
            child = self._new_node(step.states[0], features[0], key, float(step.rewards[0]),
                                   bool(step.terminated[0]), node.depth + 1)
            children[key] = child
        return child

    def _simulate(self, root: SearchNode) -> None:
        cfg = self.config
        path: list[tuple[SearchNode, int, SearchNode]] = []
        node = root
        node.visits += 1
        while True:  # ret: the value of the leaf's state onwards (its entering reward is on the edge)
            if node.terminal:
                ret = node.reward * self._terminal_scale  # absorbing: the entering reward, forever
                break
            if not node.expanded and node.depth < cfg.horizon:
                ret = self._expand(node)
                break
            if node.depth >= cfg.horizon:
                ret = float(self._leaf_values(node.state[None], node.features[None])[0])
                break
            action = self.rule.select(node, cfg, self._rng)
            child = self._outcome(node, action)
            child.visits += 1
            path.append((node, action, child))
            node = child
        for parent, action, child in reversed(path):
            ret = child.reward + cfg.gamma * ret
            parent.counts[action] += 1
            parent.value_sums[action] += ret

    def _leaf_values(self, states: np.ndarray, features: np.ndarray) -> np.ndarray:
        """Value of each of ``K`` leaf states: the mean discounted return of M epsilon-greedy team
        roll-outs from it (all ``K x M`` as one batch), or ``max_a Q-hat`` with ``rollout_length=0``."""
        cfg = self.config
        if cfg.rollout_length == 0:
            return self._policy.all_q_values(features)[0][:, self._agent].max(axis=1)
        m = cfg.n_rollouts
        states = np.repeat(states, m, axis=0)
        features = np.repeat(features, m, axis=0)
        total = np.zeros(len(states))
        alive = np.arange(len(states))
        discount = 1.0
        for _ in range(cfg.rollout_length):
            actions = self._policy.epsilon_greedy(features, self._rng, cfg.epsilon)
            step = self.model.step_batch(states, actions, self._rng)
            self._steps += len(alive)
            total[alive] += discount * np.where(step.terminated, step.rewards * self._terminal_scale, step.rewards)
            discount *= cfg.gamma
            going = ~step.terminated
            if not going.any():
                break
            alive, states = alive[going], step.states[going]
            features = self.model.features(states)
        return total.reshape(-1, m).mean(axis=1)

    # -------------------------------------------------------------- results
    def _best_action(self, node: SearchNode) -> int:
        """The most visited admissible action (ties: the higher value, then the lower index)."""
        a = node.admissible
        counts = node.counts[a]
        best = np.flatnonzero(counts == counts.max())
        if len(best) > 1:
            values = node.values(self.config.prior_weight)[a][best]
            best = best[values == values.max()]
        return int(a[best[0]])

    def _edge(self, node: SearchNode, action: int, values: np.ndarray) -> tuple[Edge, SearchNode]:
        child = max(node.children[action].values(), key=lambda c: c.visits)
        return Edge(node.features, action, child.reward, child.features, child.terminal,
                    float(values[action])), child

    def _tree_edges(self, root: SearchNode) -> list[Edge]:
        """Every expanded (node, action) of the tree, each with its most visited outcome."""
        edges: list[Edge] = []
        stack = [root]
        while stack:
            node = stack.pop()
            if node.terminal or not node.expanded:
                continue
            values = node.values(self.config.prior_weight)
            for action, children in node.children.items():
                edges.append(self._edge(node, action, values)[0])
                stack.extend(children.values())
        return edges

    def _principal_variation(self, root: SearchNode) -> tuple[list[Edge], list[Edge]]:
        """The most visited path through expanded nodes and the sample edges along it."""
        pv: list[Edge] = []
        samples: list[Edge] = []
        node = root
        while node.expanded and not node.terminal:
            best_action = self._best_action(node)
            values = node.values(self.config.prior_weight)
            tried = node.admissible.tolist() if self.config.samples == "tried" else [best_action]
            for action in tried:
                edge, child = self._edge(node, action, values)
                samples.append(edge)
                if action == best_action:
                    pv.append(edge)
                    next_node = child
            node = next_node
        return pv, samples
