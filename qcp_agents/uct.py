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

from qcp_envs.core import Scenario
from qcp_envs.checks import check_positive_int, check_probability


class TeamPolicy(Protocol):
    """What the search needs from the learned policies (see :class:`qcp_agents.policies.QPolicy`)."""

    n_agents: int
    n_actions: int

    def q_values(self, agent: int, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def all_q_values(self, features: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...

    def all_q_means(self, features: np.ndarray) -> np.ndarray: ...

    def epsilon_greedy(self, features: np.ndarray, rng: np.random.Generator, epsilon: float) -> np.ndarray: ...


@dataclass
class SearchConfig:
    """Parameters of one UCT search. Defaults: the paper's H, M, C and gamma (Sec. IV-A); the rest
    is not given by the paper (see docs/algorithm.md)."""

    horizon: int = 4  # H: nodes deeper than this are not expanded (roll-outs value them)
    n_simulations: int = 24  # descents per search, each expanding at most one node
    n_rollouts: int = 3  # M, per expanded successor
    rollout_length: int = 8  # roll-out cap (0: value a leaf by max_a Q-hat instead)
    rollout_tail: str = "none"  # a roll-out cut by the cap: "none" ends it there, "value" adds
    # gamma^L max_a Q-hat(s_L, a), the learned estimate of the rest of the paper's "until terminal"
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
        if self.rollout_tail not in ("none", "value"):
            raise ValueError(f"rollout_tail must be 'none' (a capped roll-out ends there) or 'value' (its "
                             f"tail valued by max_a Q-hat), got {self.rollout_tail!r}")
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

    __slots__ = ("state", "features", "key", "admissible", "prior", "team_q", "team_greedy", "counts", "value_sums",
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
        self.team_q: np.ndarray | None = None  # (n_agents, A) Q-hat of every agent
        self.team_greedy: np.ndarray | None = None  # (n_agents,) their greedy actions: the teammates' moves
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
    #: False: a new node's admissible actions are all expanded at once (the UCT planners). True:
    #: only the action the selection picks is, and each other one when it is first picked
    #: (TD-search follows its simulation policy and generates only the states it visits).
    expands_selected_only = False

    def admissible(self, mean: np.ndarray, variance: np.ndarray, rng: np.random.Generator, iteration: int) -> np.ndarray:
        raise NotImplementedError

    def select(self, node: SearchNode, config: SearchConfig, rng: np.random.Generator) -> int:
        """Eq. 8 (:func:`ucb_scores`) over the admissible actions; ties go to the higher Q-hat, then
        at random. In plain Python: for a handful of actions it is several times faster than numpy."""
        counts, sums, prior = node.counts.tolist(), node.value_sums.tolist(), node.prior.tolist()
        w, c = config.prior_weight, config.exploration
        actions = node.admissible.tolist()
        log_total = math.log(max(sum(counts[i] for i in actions), 1.0))
        best, top = [], -math.inf
        for i in actions:
            n = counts[i]
            score = ((w * prior[i] + sums[i]) / max(w + n, 1e-12) + c * math.sqrt(log_total / n)) if n > 0 else math.inf
            if score > top:
                best, top = [i], score
            elif score == top:
                best.append(i)
        if len(best) > 1:
            high = max(prior[i] for i in best)
            best = [i for i in best if prior[i] == high]
        return best[int(rng.integers(len(best)))] if len(best) > 1 else best[0]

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

        Q-hat(s, a) >= bar_i(s) - delta_a,   delta_a ~ sigma^2(Q | s, a),

    so uncertain actions get a wider margin. ``delta="half-normal"`` (default) reads "delta ~
    sigma^2" as a draw: ``delta_a = |z| sigma_a``, ``z ~ N(0, 1)``, a half-normal whose variance is
    sigma_a^2; ``delta="variance"`` takes the symbol as the margin itself, ``delta_a = sigma_a^2``
    (smaller than sigma_a while sigma_a < 1: it widens the set less while Q-hat is uncertain).
    The paper adds that "an action can be randomly determined to be admissible with eps_A
    probability", which reads two ways: ``random_admission="one"`` (default), with
    probability ``eps_admissible`` one uniformly drawn inadmissible action joins the set;
    ``"each"``, every inadmissible action joins with that probability (docs/algorithm.md measures
    both). The greedy action always is admissible, so the set is never empty.

    The bar: with ``threshold="range"`` (default) ``bar = max - (1 - lambda_i) (max - min)`` over the
    node's actions, lambda of the way from the worst action to the best: independent of the
    reward's offset and scale. ``threshold="max"`` is the paper's literal ``lambda_i * max_a Q-hat``,
    which admits everything while the values are positive and differ by a few percent, and
    over-prunes when they are negative (the two agree when the worst action is worth 0).

    lambda starts at ``lambda_0`` and grows with the iteration ``i`` towards ``lambda_max``:
    ``lambda_schedule="quadratic"`` (default) ``lambda_max - (lambda_max - lambda_0) / i**2``
    (0.5, 0.875, 0.94, 0.97, ...), ``"harmonic"`` the same with ``i`` (0.5, 0.75, 0.83, ... 0.99
    at i = 49), ``"linear"`` ``min(lambda_max, lambda_0 + lambda_growth * (i - 1))``. The measured
    effect of each is in docs/algorithm.md.
    """

    name = "qcp"
    THRESHOLDS = ("range", "max")
    SCHEDULES = ("harmonic", "quadratic", "linear")
    RANDOM_ADMISSIONS = ("one", "each")
    DELTAS = ("half-normal", "variance")

    def __init__(self, lambda_0: float = 0.5, lambda_growth: float = 0.01, lambda_max: float = 1.0,
                 eps_admissible: float = 0.3, threshold: str = "range", lambda_schedule: str = "quadratic",
                 random_admission: str = "one", delta: str = "half-normal") -> None:
        if delta not in self.DELTAS:
            raise ValueError(f"delta must be 'half-normal' (|z| sigma, a draw of variance sigma^2) or 'variance' "
                             f"(sigma^2 itself), got {delta!r}")
        self.delta = delta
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
        variance = np.maximum(variance, 0.0)
        if self.delta == "variance":
            delta = variance
        else:
            delta = np.abs(rng.standard_normal(len(mean))) * np.sqrt(variance)
        delta = np.where(np.isinf(variance), np.inf, delta)  # no data for the action (support_radius): admitted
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
                "threshold": self.threshold, "delta": self.delta}


class EpsilonGreedySearch(ExpansionRule):
    """TD-search (Silver, Sutton and Mueller 2012): every action is a candidate, but the simulation
    policy is epsilon-greedy on the value estimate, with no upper confidence bound, and only the
    states it visits are generated: at a new node the action it picks, any other action when it
    first picks that one ("greedily following the estimated value function", the paper's Sec. IV-B)."""

    name = "td-search"
    expands_selected_only = True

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
    root: "RootSummary | None" = None  # what the root saw (admission, values, teammates): for diagnosis


@dataclass
class RootSummary:
    """The root of a finished search, as the diagnosis of a run reads it (benchmarks.failure_bench)."""

    admissible: np.ndarray  # the actions the rule admitted
    prior: np.ndarray  # Q-hat(s, .) of the searching agent, (A,)
    counts: np.ndarray  # visits of each action, (A,)
    values: np.ndarray  # each action's value: Q-hat prior refined by the backed-up returns, (A,)
    team_greedy: np.ndarray  # the action the search modelled for every agent (teammates: greedy on Q-hat)


class _Tree:
    """One agent's search tree and its bookkeeping, while a (team) search runs."""

    __slots__ = ("agent", "root", "expanded_keys", "steps", "expansions")

    def __init__(self, agent: int, root: SearchNode) -> None:
        self.agent, self.root = agent, root
        self.expanded_keys: list[bytes] = []
        self.steps = 0
        self.expansions = 0


class UCTSearch:
    """UCT with a pluggable :class:`ExpansionRule` (see the module docstring): :meth:`run` searches
    for one agent; :meth:`run_team` runs every agent's search from the same state in lockstep, one
    simulation of each at a time, so that their model steps and Q-hat queries go out as one batch
    (the trees stay separate: the same results as separate searches, up to the random draws)."""

    def __init__(self, model: Scenario, config: SearchConfig, rule: ExpansionRule) -> None:
        self.model = model
        self.config = config
        self.rule = rule
        self._terminal_scale = 1.0 / (1.0 - config.gamma)

    def run(self, root_state: np.ndarray, agent: int, policy: TeamPolicy, rng: np.random.Generator,
            iteration: int = 1) -> SearchResult:
        """Agent ``agent``'s search from ``root_state``."""
        return self.run_team(root_state, policy, rng, iteration, agents=(agent,))[0]

    def run_team(self, root_state: np.ndarray, policy: TeamPolicy, rng: np.random.Generator, iteration: int = 1,
                 agents=None) -> list[SearchResult]:
        """The searches of ``agents`` (default: every agent) from ``root_state``, in lockstep."""
        self._policy, self._rng, self._iteration = policy, rng, iteration
        root_state = np.asarray(root_state, dtype=np.float64)
        features = self.model.features(root_state[None])[0]
        key = self.model.feature_keys(features).tobytes()
        agents = tuple(range(policy.n_agents)) if agents is None else tuple(agents)
        trees = [_Tree(agent, SearchNode(root_state, features, key, 0.0, False, 0)) for agent in agents]
        for _ in range(self.config.n_simulations):
            self._simulate(trees)
        results = []
        for tree in trees:
            pv, samples = self._principal_variation(tree.root)
            if self.config.samples == "tree":
                samples = self._tree_edges(tree.root)
            root = tree.root
            summary = RootSummary(root.admissible, root.prior, root.counts, root.values(self.config.prior_weight),
                                  root.team_greedy)
            results.append(SearchResult(pv, samples, len(tree.expanded_keys), tree.expanded_keys, tree.steps,
                                        tree.expansions, self._best_action(root), summary))
        self._policy = None  # the trees are freed with the last references to their roots
        return results

    # -------------------------------------------------------------- tree
    def _new_node(self, state, features, key, reward, terminal, depth) -> SearchNode:
        return SearchNode(state, features, key, reward, terminal, depth)

    def _joint_actions(self, nodes: list[SearchNode], agents: list[int], actions: list[np.ndarray]) -> np.ndarray:
        """One row per (node, own action): the teammates act greedy on their Q-hat at the node
        (ties to the lowest index; epsilon-greedy with ``tree_epsilon``), the searching agent as given."""
        joint = np.repeat(np.stack([node.team_greedy for node in nodes]), [len(a) for a in actions], axis=0)
        if self.config.tree_epsilon > 0.0:
            explore = self._rng.random(joint.shape) < self.config.tree_epsilon
            if explore.any():
                joint = np.where(explore, self._rng.integers(0, self._policy.n_actions, joint.shape), joint)
        rows = np.arange(len(joint))
        joint[rows, np.repeat(agents, [len(a) for a in actions])] = np.concatenate(actions)
        return joint

    def _step(self, nodes: list[SearchNode], agents: list[int], actions: list[np.ndarray]):
        """One batched model call: every node's state with each of its actions."""
        joint = self._joint_actions(nodes, agents, actions)
        states = np.repeat(np.stack([node.state for node in nodes]), [len(a) for a in actions], axis=0)
        step = self.model.step_batch(states, joint, self._rng)
        features = self.model.features(step.states)
        return step, features, self.model.feature_keys(features)

    def _successor(self, tree: _Tree, node: SearchNode, key_row: np.ndarray) -> bytes:
        """Count a successor of ``node`` (once per node: its distinct successors) and give its key."""
        key = key_row.tobytes()
        if key not in node.successors:
            node.successors.add(key)
            tree.expanded_keys.append(key)
        return key

    def _expand(self, trees: list[_Tree], nodes: list[SearchNode],
                horizon: list[tuple[_Tree, SearchNode]] = ()) -> tuple[list[float], list[float]]:
        """Expand each node for its tree's agent: admit the rule's actions, generate all nodes'
        admissible successors in one batched model call and value them by M roll-outs each, in one
        batch with the roll-outs of the ``horizon`` leaves (the simulations that reached depth H);
        returns each node's value (its best action's) and each horizon leaf's."""
        cfg = self.config
        mean, var = self._policy.all_q_values(np.stack([node.features for node in nodes]))  # (K, n, A) each
        agents = [tree.agent for tree in trees]
        admissible = []
        for k, (node, agent) in enumerate(zip(nodes, agents)):
            node.team_q = mean[k]
            node.team_greedy = mean[k].argmax(axis=1)
            node.prior = mean[k, agent]
            admissible.append(np.asarray(self.rule.admissible(node.prior, var[k, agent], self._rng, self._iteration),
                                         dtype=np.int64))
            node.counts = np.zeros(self._policy.n_actions)
            node.value_sums = np.zeros(self._policy.n_actions)
        expanded = admissible
        if self.rule.expands_selected_only:
            for node, adm in zip(nodes, admissible):
                node.admissible = adm  # select reads it; the node counts as expanded below
            expanded = [np.array([self.rule.select(node, cfg, self._rng)]) for node in nodes]
        step, features, keys = self._step(nodes, agents, expanded)
        owner = np.repeat(np.arange(len(nodes)), [len(a) for a in expanded])
        returns = np.where(step.terminated, step.rewards * self._terminal_scale, step.rewards)
        alive = np.flatnonzero(~step.terminated)
        values, horizon_values = self._value_leaves(horizon, step.states[alive], features[alive],
                                                    [trees[k] for k in owner[alive]])
        returns[alive] += cfg.gamma * values
        out, row = [], 0
        for tree, node, adm, generated in zip(trees, nodes, admissible, expanded):
            tree.steps += len(generated)
            tree.expansions += 1
            for action in generated.tolist():
                key = self._successor(tree, node, keys[row])
                child = self._new_node(step.states[row], features[row], key, float(step.rewards[row]),
                                       bool(step.terminated[row]), node.depth + 1)
                child.visits = 1
                node.children[action] = {key: child}
                node.counts[action] = 1.0
                node.value_sums[action] = returns[row]
                row += 1
            node.admissible = adm  # set last: the node counts as expanded once its children exist
            out.append(float(node.values(cfg.prior_weight)[generated].max()))
        return out, horizon_values

    def _value_leaves(self, horizon: list[tuple[_Tree, SearchNode]], states: np.ndarray | None = None,
                      features: np.ndarray | None = None, owners: list[_Tree] = ()) -> tuple[np.ndarray, list[float]]:
        """Roll out the new successors (``states``, each of the tree in ``owners``) and the horizon
        leaves as one batch (one model call per roll-out step for the whole simulation), charge each
        tree its roll-outs' steps; returns the successors' values and the leaves'."""
        owners = list(owners) + [tree for tree, _ in horizon]
        if not owners:
            return np.zeros(0), []
        if horizon:
            leaf_states = np.stack([node.state for _, node in horizon])
            leaf_features = np.stack([node.features for _, node in horizon])
            states = leaf_states if states is None else np.concatenate([states, leaf_states])
            features = leaf_features if features is None else np.concatenate([features, leaf_features])
        values, steps = self._leaf_values(states, features, [tree.agent for tree in owners])
        for tree, n in zip(owners, steps):
            tree.steps += int(n)
        n = len(owners) - len(horizon)
        return values[:n], [float(v) for v in values[n:]]

    def _outcomes(self, trees: list[_Tree], nodes: list[SearchNode], actions: list[int]) -> list[SearchNode]:
        """Draw the outcome of each node's selected action again (slips, exploring teammates), all
        in one model call; a new outcome becomes a new child."""
        step, features, keys = self._step(nodes, [t.agent for t in trees], [np.array([a]) for a in actions])
        children = []
        for k, (tree, node, action) in enumerate(zip(trees, nodes, actions)):
            tree.steps += 1
            key = keys[k].tobytes()
            outcomes = node.children.setdefault(action, {})  # new for an action TD-search had not picked yet
            child = outcomes.get(key)
            if child is None:
                self._successor(tree, node, keys[k])
                child = self._new_node(step.states[k], features[k], key, float(step.rewards[k]),
                                       bool(step.terminated[k]), node.depth + 1)
                outcomes[key] = child
            children.append(child)
        return children

    def _simulate(self, trees: list[_Tree]) -> None:
        """One simulation of every tree: the descents advance level by level together, then the
        leaves are expanded (or rolled out at the horizon) together, then each path is backed up."""
        cfg = self.config
        nodes = [tree.root for tree in trees]
        paths: list[list[tuple[SearchNode, int, SearchNode]]] = [[] for _ in trees]
        leaf = [0.0] * len(trees)  # value of each leaf's state onwards (its entering reward is on the edge)
        expand, horizon = [], []
        descending = list(range(len(trees)))
        for node in nodes:
            node.visits += 1
        while descending:
            going = []
            for i in descending:
                node = nodes[i]
                if node.terminal:
                    leaf[i] = node.reward * self._terminal_scale  # absorbing: the entering reward, forever
                elif node.depth >= cfg.horizon:
                    horizon.append(i)
                elif not node.expanded:
                    expand.append(i)
                else:
                    going.append(i)
            if going:
                actions = [self.rule.select(nodes[i], cfg, self._rng) for i in going]
                children = self._outcomes([trees[i] for i in going], [nodes[i] for i in going], actions)
                for i, action, child in zip(going, actions, children):
                    child.visits += 1
                    paths[i].append((nodes[i], action, child))
                    nodes[i] = child
            descending = going
        leaves = [(trees[i], nodes[i]) for i in horizon]
        if expand:  # every leaf's roll-outs in one batch, with the expansions' successors
            values, horizon_values = self._expand([trees[i] for i in expand], [nodes[i] for i in expand], leaves)
        else:
            values, horizon_values = [], self._value_leaves(leaves)[1]
        for i, value in zip(expand + horizon, values + horizon_values):
            leaf[i] = value
        for path, ret in zip(paths, leaf):
            for parent, action, child in reversed(path):
                ret = child.reward + cfg.gamma * ret
                parent.counts[action] += 1
                parent.value_sums[action] += ret

    def _leaf_values(self, states: np.ndarray, features: np.ndarray, agents: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Value of each of ``K`` leaf states for its agent: the mean discounted return of M
        epsilon-greedy team roll-outs from it (all ``K x M`` as one batch), or ``max_a Q-hat`` with
        ``rollout_length=0``; and the model steps each leaf's roll-outs took, ``(K,)`` each."""
        cfg = self.config
        if cfg.rollout_length == 0:
            q = self._policy.all_q_means(features)
            return q[np.arange(len(agents)), agents].max(axis=1), np.zeros(len(agents), dtype=np.int64)
        m = cfg.n_rollouts
        states = np.repeat(states, m, axis=0)
        features = np.repeat(features, m, axis=0)
        total = np.zeros(len(states))
        steps = np.zeros(len(states), dtype=np.int64)
        alive = np.arange(len(states))
        discount = 1.0
        for _ in range(cfg.rollout_length):
            actions = self._policy.epsilon_greedy(features, self._rng, cfg.epsilon)
            step = self.model.step_batch(states, actions, self._rng)
            steps[alive] += 1
            total[alive] += discount * np.where(step.terminated, step.rewards * self._terminal_scale, step.rewards)
            discount *= cfg.gamma
            going = ~step.terminated
            if not going.any():
                alive = alive[:0]
                break
            alive, states = alive[going], step.states[going]
            features = self.model.features(states)
        if cfg.rollout_tail == "value" and len(alive):  # cut by the cap: the learned value of the rest
            owner = np.repeat(np.asarray(agents), m)[alive]
            q = self._policy.all_q_means(features)
            total[alive] += discount * q[np.arange(len(alive)), owner].max(axis=1)
        return total.reshape(-1, m).mean(axis=1), steps.reshape(-1, m).sum(axis=1)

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
            tried = [a for a in node.admissible.tolist() if a in node.children] if self.config.samples == "tried" \
                else [best_action]
            for action in tried:
                edge, child = self._edge(node, action, values)
                samples.append(edge)
                if action == best_action:
                    pv.append(edge)
                    next_node = child
            node = next_node
        return pv, samples
