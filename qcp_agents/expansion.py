"""The expansion rules of the UCT search: which actions of a new node the search may try, and how
a simulation picks among them. The planners differ only here (docs/algorithm.md, "Expansion
rules"): vanilla-UCT admits every action (:class:`AllActions`), random-UCT one drawn at random
(:class:`OneRandomAction`), Q-CP those its learned Q-values do not rule out (:class:`QCPAdmissible`),
TD-search every action but follows its value estimate epsilon-greedily and generates only the
states it visits (:class:`EpsilonGreedySearch`). The UCT rules select by Eq. 8 (:func:`ucb_scores`).

A rule reads a node of :mod:`qcp_agents.uct` (``admissible``, ``counts``, ``prior``, ``values()``)
and the search's config (``exploration``); it keeps no state of a search.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from qcp_agents.config import AdmissionConfig
from qcp_envs.checks import check_probability


def ucb_scores(values: Sequence[float], counts: Sequence[float], exploration: float) -> list[float]:
    """Eq. 8 over a node's admissible actions: ``value + C * sqrt(log(sum counts) / count)``;
    untried actions score +inf. In plain Python: for a handful of actions it is several times
    faster than numpy."""
    log_total = math.log(max(sum(counts), 1.0))
    return [value + exploration * math.sqrt(log_total / n) if n > 0 else math.inf
            for value, n in zip(values, counts)]


#: the rules' kinds in a :class:`CompiledRule` (one branch each in the compiled search's
#: ``_admissible`` and ``_select``)
RULE_ALL, RULE_RANDOM, RULE_QCP, RULE_TD = 0, 1, 2, 3


class CompiledRule(NamedTuple):
    """A rule as the compiled search (:mod:`qcp_agents.compiled_search`) runs it, from
    :meth:`ExpansionRule.compiled`: its kind and its settings at one iteration (tests/
    test_compiled_search.py checks every kind against the rule's own methods)."""

    kind: int
    threshold_multiplier: float = 0.0
    threshold_range: bool = False
    delta_variance: bool = False
    random_each: bool = False
    eps_admissible: float = 0.0
    epsilon: float = 0.0


def _own_methods(rule, cls) -> bool:
    """Whether ``rule`` chooses as ``cls`` does (a subclass that overrides neither method does)."""
    return all(getattr(type(rule), m) is getattr(cls, m) for m in ("admissible", "select"))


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

    def select(self, node, config, rng: np.random.Generator) -> int:
        """Eq. 8 (:func:`ucb_scores`, C = ``config.exploration``) over the node's admissible
        actions; ties go to the higher Q-hat, then at random."""
        actions = node.admissible.tolist()
        values, counts, prior = node.values().tolist(), node.counts.tolist(), node.prior.tolist()
        scores = ucb_scores([values[i] for i in actions], [counts[i] for i in actions], config.exploration)
        top = max(scores)
        best = [i for i, score in zip(actions, scores) if score == top]
        if len(best) > 1:
            high = max(prior[i] for i in best)
            best = [i for i in best if prior[i] == high]
        return best[int(rng.integers(len(best)))] if len(best) > 1 else best[0]

    def describe(self) -> dict:
        return {"rule": self.name}

    def compiled(self, iteration: int) -> CompiledRule | None:
        """This rule at ``iteration`` as the compiled search runs it, or None (default): a rule
        of one's own runs on the Python search."""
        return None


class AllActions(ExpansionRule):
    """vanilla-UCT: every action of the agent is expanded at every node."""

    name = "vanilla-uct"

    def admissible(self, mean, variance, rng, iteration):
        return np.arange(len(mean))

    def compiled(self, iteration):
        return CompiledRule(RULE_ALL) if _own_methods(self, AllActions) else None


class OneRandomAction(ExpansionRule):
    """random-UCT: one action, drawn uniformly, is expanded at each node."""

    name = "random-uct"

    def admissible(self, mean, variance, rng, iteration):
        return np.array([rng.integers(len(mean))])

    def compiled(self, iteration):
        return CompiledRule(RULE_RANDOM) if _own_methods(self, OneRandomAction) else None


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

    def __init__(self, lambda_0: float = 0.5, lambda_growth: float = 0.01, lambda_max: float = 1.0,
                 eps_admissible: float = 0.3, threshold: str = "range", lambda_schedule: str = "quadratic",
                 random_admission: str = "one", delta: str = "half-normal") -> None:
        settings = AdmissionConfig(threshold=threshold, lambda_schedule=lambda_schedule, lambda_growth=lambda_growth,
                                   lambda_max=lambda_max, random_admission=random_admission, delta=delta)  # checked there
        self.threshold, self.lambda_schedule, self.delta = settings.threshold, settings.lambda_schedule, settings.delta
        self.random_admission = settings.random_admission
        self.lambda_growth, self.lambda_max = float(settings.lambda_growth), float(settings.lambda_max)
        self.lambda_0 = check_probability("lambda_0", lambda_0)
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

    def compiled(self, iteration):
        if not (_own_methods(self, QCPAdmissible)
                and type(self).threshold_multiplier is QCPAdmissible.threshold_multiplier):
            return None
        return CompiledRule(RULE_QCP, float(self.threshold_multiplier(iteration)), self.threshold == "range",
                            self.delta == "variance", self.random_admission == "each", float(self.eps_admissible))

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
        values = node.values()[node.admissible]
        best = np.flatnonzero(values == values.max())
        return int(node.admissible[best[rng.integers(len(best))] if len(best) > 1 else best[0]])

    def compiled(self, iteration):
        return CompiledRule(RULE_TD, epsilon=float(self.epsilon)) if _own_methods(self, EpsilonGreedySearch) else None

    def describe(self) -> dict:
        return {"rule": self.name, "epsilon": self.epsilon}

