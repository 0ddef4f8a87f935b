"""One UCT core for every planner of the benchmark; planners differ only in their expansion rule
(:mod:`qcp_agents.expansion`), and leaves are valued by an evaluator (:mod:`qcp_agents.evaluators`).

A search plans for one agent ``j`` from a root state. Teammates act greedily on their current
Q-hat inside the tree (the paper does not model joint actions), and every transition goes through
the game's pure model, so nothing outside the search is touched. The tree grows the way the paper
counts it ("vanilla-UCT expands every possible action", "random-UCT expands only one random
action"):

* **expansion**: a node, when first reached, asks the rule for its *admissible* actions and
  generates their successors in one batched model call (teammates greedy, slips drawn); each
  successor is valued at once by the evaluator (by default ``n_rollouts`` (M) roll-outs of every
  agent's epsilon-greedy policy), all admissible actions' valuations as one batch. These
  successors are the node's *expanded states*: what the explored-states count counts and what
  pruning saves, in states and in simulator steps alike;
* **one simulation** descends from the root through expanded nodes, picking one admissible action
  per node with the rule's selection (Q-CP: Eq. 8) and drawing that action's outcome again from
  the model (a new outcome is a new child), until it reaches a node not yet expanded (it is
  expanded, and its best action's value is its value) or the horizon H (the leaf is valued by
  the evaluator); the discounted return is backed up the path.

Success is absorbing: a terminal state with reward ``r`` is worth ``r / (1 - gamma)``, so no
planner learns to avoid finishing the task because the episode would stop paying.

The search hands back the principal variation (the most visited actions and outcomes) and the
(s, a_j, r, s') edges from which Q-CP builds its Eq. 1 samples. A :class:`UCTSearch` keeps no
state of a call: one object serves calls one after another, nested or from several threads.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from qcp_agents.config import ROLLOUT_TAILS, SAMPLES
from qcp_agents.evaluators import Evaluator, RolloutEvaluator, TeamPolicy
from qcp_agents.expansion import ExpansionRule
from qcp_envs.checks import check_choice, check_positive_float, check_positive_int, check_probability
from qcp_envs.core import Scenario

#: Q-hat(s, a) enters a node's action value as this many virtual visits of (s, a), then the
#: backed-up returns refine it. Fixed: no other weight was ever measured.
PRIOR_WEIGHT = 1.0



@dataclass
class SearchConfig:
    """Parameters of one UCT search. Defaults: the paper's H, M, C and gamma (Sec. IV-A); the rest
    is not given by the paper (see docs/algorithm.md). Each equals the planners' default
    (:class:`~qcp_agents.planner.UCTPlanner`), which passes its own values."""

    horizon: int = 4  # H: nodes deeper than this are not expanded (the evaluator values them)
    n_simulations: int = 32  # descents per search, each expanding at most one node
    n_rollouts: int = 3  # M, per expanded successor
    rollout_length: int = 8  # roll-out cap
    rollout_tail: str = "none"  # a roll-out cut by the cap: "none" ends it there, "value" adds
    # gamma^L max_a Q-hat(s_L, a), the learned estimate of the rest of the paper's "until terminal"
    exploration: float = 0.7  # C in Eq. 8
    gamma: float = 0.8
    epsilon: float = 0.1  # roll-outs: every agent acts epsilon-greedy (the paper's step 2c)
    samples: str = "tried"  # "tried": every expanded action of the principal variation's nodes;
    # "tree": every expanded action of every expanded node

    def __post_init__(self) -> None:
        check_positive_int("horizon", self.horizon)
        check_positive_int("n_simulations", self.n_simulations)
        check_positive_int("n_rollouts", self.n_rollouts)
        check_positive_int("rollout_length", self.rollout_length)
        check_choice("rollout_tail", self.rollout_tail, ROLLOUT_TAILS, ROLLOUT_TAILS)
        check_probability("gamma", self.gamma)
        if self.gamma >= 1.0:
            raise ValueError(f"gamma must be < 1 (success is valued r / (1 - gamma)), got {self.gamma}")
        check_probability("epsilon", self.epsilon)
        check_positive_float("exploration", self.exploration, allow_zero=True)
        check_choice("samples", self.samples, SAMPLES, SAMPLES)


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

    def values(self) -> np.ndarray:
        """Q of each action: Q-hat as ``PRIOR_WEIGHT`` virtual visits, refined by backed-up returns."""
        return (PRIOR_WEIGHT * self.prior + self.value_sums) / np.maximum(PRIOR_WEIGHT + self.counts, 1e-12)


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
    steps: int = 1  # the steps ``reward`` spans: >1 for an n-step return along executed steps, whose
    last_reward: float | None = None  # last step's reward values a terminal end (None: ``reward``)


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
    visited_keys: list[bytes] | None = None  # keys of every state the search's transitions produced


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

    __slots__ = ("agent", "root", "expanded_keys", "steps", "expansions", "visited")

    def __init__(self, agent: int, root: SearchNode) -> None:
        self.agent, self.root = agent, root
        self.expanded_keys: list[bytes] = []
        self.steps = 0
        self.expansions = 0
        self.visited = VisitedKeys()  # every state a transition of this tree's search produced


class VisitedKeys:
    """The distinct state keys one search's transitions produced, in the order first seen
    (``SearchResult.visited_keys``): what a planner counts as the states it visited."""

    __slots__ = ("keys", "_seen")

    def __init__(self) -> None:
        self.keys: list[bytes] = []
        self._seen: set[bytes] = set()

    def add(self, key: bytes) -> None:
        if key not in self._seen:
            self._seen.add(key)
            self.keys.append(key)

    def add_rows(self, rows: np.ndarray) -> None:
        for row in rows:
            self.add(row.tobytes())


@dataclass(frozen=True)
class _Call:
    """What one :meth:`UCTSearch.run_team` call searches with, handed down the call rather than
    kept on the search (so one search object serves nested and concurrent calls)."""

    policy: TeamPolicy
    rng: np.random.Generator
    iteration: int


class UCTSearch:
    """UCT with a pluggable :class:`~qcp_agents.expansion.ExpansionRule` (see the module
    docstring): :meth:`run` searches for one agent; :meth:`run_team` runs every agent's search from
    the same state in lockstep, one simulation of each at a time, so that their model steps and
    Q-hat queries go out as one batch (the trees stay separate: the same results as separate
    searches, up to the random draws). ``evaluator`` values the leaves; by default the config's
    roll-outs (:class:`~qcp_agents.evaluators.RolloutEvaluator`)."""

    def __init__(self, model: Scenario, config: SearchConfig, rule: ExpansionRule,
                 evaluator: Evaluator | None = None) -> None:
        self.model = model
        self.config = config
        self.rule = rule
        self.evaluator = evaluator if evaluator is not None else RolloutEvaluator(
            model, config.n_rollouts, config.rollout_length, config.gamma, config.epsilon, config.rollout_tail)
        self._terminal_scale = 1.0 / (1.0 - config.gamma)
        # an evaluator that can say which states its valuations visited (the roll-outs' steps):
        # ``SearchResult.visited_keys`` lists them; another evaluator's are not listed
        self._records_visits = isinstance(self.evaluator, RolloutEvaluator)

    def run(self, root_state: np.ndarray, agent: int, policy: TeamPolicy, rng: np.random.Generator,
            iteration: int = 1) -> SearchResult:
        """Agent ``agent``'s search from ``root_state``."""
        return self.run_team(root_state, policy, rng, iteration, agents=(agent,))[0]

    def run_team(self, root_state: np.ndarray, policy: TeamPolicy, rng: np.random.Generator, iteration: int = 1,
                 agents=None) -> list[SearchResult]:
        """The searches of ``agents`` (default: every agent) from ``root_state``, in lockstep."""
        call = _Call(policy, rng, iteration)
        root_state = np.asarray(root_state, dtype=np.float64)
        features = self.model.features(root_state[None])[0]
        key = self.model.feature_keys(features).tobytes()
        agents = tuple(range(policy.n_agents)) if agents is None else tuple(agents)
        trees = [_Tree(agent, SearchNode(root_state, features, key, 0.0, False, 0)) for agent in agents]
        for _ in range(self.config.n_simulations):
            self._simulate(call, trees)
        results = []
        for tree in trees:
            root = tree.root
            pv, samples = self._principal_variation(root)
            if self.config.samples == "tree":
                samples = self._tree_edges(root)
            summary = RootSummary(root.admissible, root.prior, root.counts, root.values(), root.team_greedy)
            results.append(SearchResult(pv, samples, len(tree.expanded_keys), tree.expanded_keys, tree.steps,
                                        tree.expansions, self._best_action(root), summary, tree.visited.keys))
        return results

    # -------------------------------------------------------------- tree
    def _new_node(self, state, features, key, reward, terminal, depth) -> SearchNode:
        return SearchNode(state, features, key, reward, terminal, depth)

    def _step(self, call: _Call, nodes: list[SearchNode], agents: list[int], actions: list[np.ndarray]):
        """One batched model call: every node's state with each of its actions, the searching
        agent's as given, the teammates' greedy on their Q-hat at the node (ties to the lowest index)."""
        sizes = [len(a) for a in actions]
        joint = np.repeat(np.stack([node.team_greedy for node in nodes]), sizes, axis=0)
        joint[np.arange(len(joint)), np.repeat(agents, sizes)] = np.concatenate(actions)
        states = np.repeat(np.stack([node.state for node in nodes]), sizes, axis=0)
        step = self.model.step_batch(states, joint, call.rng)
        features = self.model.features(step.states)
        return step, features, self.model.feature_keys(features)

    def _successor(self, tree: _Tree, node: SearchNode, key_row: np.ndarray) -> bytes:
        """Count a successor of ``node`` (once per node: its distinct successors) and give its key."""
        key = key_row.tobytes()
        if key not in node.successors:
            node.successors.add(key)
            tree.expanded_keys.append(key)
        return key

    def _expand(self, call: _Call, trees: list[_Tree], nodes: list[SearchNode],
                horizon: list[tuple[_Tree, SearchNode]] = ()) -> tuple[list[float], list[float]]:
        """Expand each node for its tree's agent: admit the rule's actions, generate all nodes'
        admissible successors in one batched model call and value them with the evaluator, in one
        batch with the ``horizon`` leaves (the simulations that reached depth H); returns each
        node's value (its best action's) and each horizon leaf's."""
        cfg = self.config
        mean, var = call.policy.all_q_values(np.stack([node.features for node in nodes]))  # (K, n, A) each
        agents = [tree.agent for tree in trees]
        admissible = []
        for k, (node, agent) in enumerate(zip(nodes, agents)):
            node.team_q = mean[k]
            node.team_greedy = mean[k].argmax(axis=1)
            node.prior = mean[k, agent]
            admissible.append(np.asarray(self.rule.admissible(node.prior, var[k, agent], call.rng, call.iteration),
                                         dtype=np.int64))
            node.counts = np.zeros(call.policy.n_actions)
            node.value_sums = np.zeros(call.policy.n_actions)
        expanded = admissible
        if self.rule.expands_selected_only:
            for node, adm in zip(nodes, admissible):
                node.admissible = adm  # select reads it; the node counts as expanded below
            expanded = [np.array([self.rule.select(node, cfg, call.rng)]) for node in nodes]
        step, features, keys = self._step(call, nodes, agents, expanded)
        owner = np.repeat(np.arange(len(nodes)), [len(a) for a in expanded])
        returns = np.where(step.terminated, step.rewards * self._terminal_scale, step.rewards)
        alive = np.flatnonzero(~step.terminated)
        values, horizon_values = self._value_leaves(call, horizon, step.states[alive], features[alive],
                                                    [trees[k] for k in owner[alive]])
        returns[alive] += cfg.gamma * values
        out, row = [], 0
        for tree, node, adm, generated in zip(trees, nodes, admissible, expanded):
            tree.steps += len(generated)
            tree.expansions += 1
            for action in generated.tolist():
                key = self._successor(tree, node, keys[row])
                tree.visited.add(key)
                child = self._new_node(step.states[row], features[row], key, float(step.rewards[row]),
                                       bool(step.terminated[row]), node.depth + 1)
                child.visits = 1
                node.children[action] = {key: child}
                node.counts[action] = 1.0
                node.value_sums[action] = returns[row]
                row += 1
            node.admissible = adm  # set last: the node counts as expanded once its children exist
            out.append(float(node.values()[generated].max()))
        return out, horizon_values

    def _value_leaves(self, call: _Call, horizon: list[tuple[_Tree, SearchNode]], states: np.ndarray | None = None,
                      features: np.ndarray | None = None, owners: list[_Tree] = ()) -> tuple[np.ndarray, list[float]]:
        """Value the new successors (``states``, each of the tree in ``owners``) and the horizon
        leaves as one batch (for the roll-outs: one model call per roll-out step for the whole
        simulation), charge each tree its valuation's steps; returns the successors' values and
        the leaves'."""
        owners = list(owners) + [tree for tree, _ in horizon]
        if not owners:
            return np.zeros(0), []
        if horizon:
            leaf_states = np.stack([node.state for _, node in horizon])
            leaf_features = np.stack([node.features for _, node in horizon])
            states = leaf_states if states is None else np.concatenate([states, leaf_states])
            features = leaf_features if features is None else np.concatenate([features, leaf_features])
        agents = [tree.agent for tree in owners]
        if self._records_visits:  # the roll-outs' states count as visited too
            values, steps = self.evaluator.evaluate(states, features, agents, call.policy, call.rng,
                                                    visited=[tree.visited for tree in owners])
        else:
            values, steps = self.evaluator.evaluate(states, features, agents, call.policy, call.rng)
        for tree, n in zip(owners, steps):
            tree.steps += int(n)
        n = len(owners) - len(horizon)
        return values[:n], [float(v) for v in values[n:]]

    def _outcomes(self, call: _Call, trees: list[_Tree], nodes: list[SearchNode],
                  actions: list[int]) -> list[SearchNode]:
        """Draw the outcome of each node's selected action again (slips), all in one model call; a
        new outcome becomes a new child."""
        step, features, keys = self._step(call, nodes, [t.agent for t in trees], [np.array([a]) for a in actions])
        children = []
        for k, (tree, node, action) in enumerate(zip(trees, nodes, actions)):
            tree.steps += 1
            key = keys[k].tobytes()
            tree.visited.add(key)
            outcomes = node.children.setdefault(action, {})  # new for an action TD-search had not picked yet
            child = outcomes.get(key)
            if child is None:
                self._successor(tree, node, keys[k])
                child = self._new_node(step.states[k], features[k], key, float(step.rewards[k]),
                                       bool(step.terminated[k]), node.depth + 1)
                outcomes[key] = child
            children.append(child)
        return children

    def _simulate(self, call: _Call, trees: list[_Tree]) -> None:
        """One simulation of every tree: the descents advance level by level together, then the
        leaves are expanded (or valued at the horizon) together, then each path is backed up."""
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
                actions = [self.rule.select(nodes[i], cfg, call.rng) for i in going]
                children = self._outcomes(call, [trees[i] for i in going], [nodes[i] for i in going], actions)
                for i, action, child in zip(going, actions, children):
                    child.visits += 1
                    paths[i].append((nodes[i], action, child))
                    nodes[i] = child
            descending = going
        leaves = [(trees[i], nodes[i]) for i in horizon]
        if expand:  # every leaf's valuation in one batch, with the expansions' successors
            values, horizon_values = self._expand(call, [trees[i] for i in expand], [nodes[i] for i in expand],
                                                  leaves)
        else:
            values, horizon_values = [], self._value_leaves(call, leaves)[1]
        for i, value in zip(expand + horizon, values + horizon_values):
            leaf[i] = value
        for path, ret in zip(paths, leaf):
            for parent, action, child in reversed(path):
                ret = child.reward + cfg.gamma * ret
                parent.counts[action] += 1
                parent.value_sums[action] += ret

    # -------------------------------------------------------------- results
    def _best_action(self, node: SearchNode) -> int:
        """The most visited admissible action (ties: the higher value, then the lower index)."""
        a = node.admissible
        counts = node.counts[a]
        best = np.flatnonzero(counts == counts.max())
        if len(best) > 1:
            values = node.values()[a][best]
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
            values = node.values()
            for action, children in node.children.items():
                edges.append(self._edge(node, action, values)[0])
                stack.extend(children.values())
        return edges

    def _principal_variation(self, root: SearchNode) -> tuple[list[Edge], list[Edge]]:
        """The most visited path through expanded nodes, and the edges of every action tried at
        its nodes (``samples="tried"``)."""
        pv: list[Edge] = []
        samples: list[Edge] = []
        node = root
        while node.expanded and not node.terminal:
            best_action = self._best_action(node)
            values = node.values()
            for action in node.admissible.tolist():
                if action not in node.children:
                    continue
                edge, child = self._edge(node, action, values)
                samples.append(edge)
                if action == best_action:
                    pv.append(edge)
                    next_node = child
            node = next_node
        return pv, samples
