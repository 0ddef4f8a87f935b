"""The planners' settings that the paper does not name, grouped by the part of Alg. 1 they set.

The paper's own parameters (T, H, M, C, alpha, gamma, epsilon, lambda_0, eps_A) are flat keywords of
:class:`~qcp_agents.planner.UCTPlanner` and :class:`~qcp_agents.qcp.QCP`; everything else is one of
these typed objects, passed as the object or as a plain dict of its fields (what a YAML config
gives)::

    QCP("MlpPolicy", env, rollout={"length": 16}, learning=LearningConfig(samples="tree"),
        admission={"threshold": "max"})

The approximator's settings stay in ``policy_kwargs``, as in Stable-Baselines3. Each field's
default and the measurement behind its options are in docs/algorithm.md ("The planner's parameters").
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, TypeVar

from qcp_agents.serialization import data_class
from qcp_envs.checks import check_choice, check_positive_float, check_positive_int, check_probability, reject_unknown

#: the options of each setting with what they mean (the one place; the search and the rule use them)
ROLLOUT_TAILS = {"none": "a capped roll-out ends there", "value": "its rest valued by gamma^L max_a Q-hat"}
SAMPLES = {"tried": "every expanded action of the principal variation's nodes",
           "tree": "every expanded action of every expanded node"}
TARGETS = {"q_learning": "r + gamma max_a' Q-hat(s', a'), Eq. 1 as written", "search_value": "the search's value of (s, a)"}
REFITS = {"step": "after every team step", "search": "after every search, Alg. 1 as written",
          "iteration": "once per iteration"}
THRESHOLDS = {"range": "lambda along the node's [min, max] of Q-hat", "max": "the paper's lambda * max"}
SCHEDULES = {"quadratic": "lambda_max - (lambda_max - lambda_0) / i^2", "harmonic": "the same with i",
             "linear": "lambda_0 + lambda_growth (i - 1), up to lambda_max"}
PRUNE_FROM = {"start": "Q-hat prunes from the first search (the paper)",
              "success": "every action is admitted until some robot's data holds a success"}
RANDOM_ADMISSIONS = {"one": "one random inadmissible action joins with probability eps_A",
                     "each": "every inadmissible action joins with that probability"}
DELTAS = {"half-normal": "|z| sigma, a draw of variance sigma^2", "variance": "sigma^2 itself"}

Config = TypeVar("Config", bound="_Config")


class _Config:
    """Shared by the configs: built from itself, a dict of its fields or None (the defaults)."""

    @classmethod
    def of(cls: type[Config], value: Any, name: str) -> Config:
        if value is None:
            return cls()
        if isinstance(value, cls):
            return value
        if not isinstance(value, dict):
            article = "an" if cls.__name__[0] in "AEIOU" else "a"
            raise ValueError(f"{name} must be {article} {cls.__name__} or a dict of its fields "
                             f"({', '.join(f.name for f in dataclasses.fields(cls))}), got {value!r}")
        reject_unknown(value, [f.name for f in dataclasses.fields(cls)], f"{name} field {{key!r}}")
        return cls(**value)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@data_class
@dataclass(frozen=True)
class RolloutConfig(_Config):
    """How a leaf is valued (the paper's step 2c: roll-outs "until a terminal state").

    :param length: the cap on a roll-out's steps (gamma^8 = 0.17: later rewards weigh little).
    :param tail: what a roll-out cut by the cap adds: ``"none"`` nothing; ``"value"``
        ``gamma^L max_a Q-hat(s_L, a)``, the learned value of the rest.
    """

    length: int = 8
    tail: str = "none"

    def __post_init__(self) -> None:
        check_positive_int("rollout length", self.length)
        check_choice("rollout tail", self.tail, ROLLOUT_TAILS, ROLLOUT_TAILS)


@data_class
@dataclass(frozen=True)
class LearningConfig(_Config):
    """What the searches teach ``Q-hat`` and when (Alg. 1's samples, Eq. 1 and the refit).

    :param samples: the edges of a search that become samples: ``"tried"``, every action tried at
        the principal variation's nodes (actions contrasted at the same state); ``"tree"``, every
        expanded action of every expanded node.
    :param target: the return in Eq. 1: ``"q_learning"``, ``r + gamma max_a' Q-hat(s', a')`` as the
        paper writes it; ``"search_value"``, the search's backed-up estimate of Q(s, a). Every refit
        recomputes the targets of the whole aggregated dataset with the current ``Q-hat``.
    :param refit: when ``Q-hat`` is refit: ``"step"`` after every team step, every agent on its own
        new samples (the agents' searches of one step share one ``Q-hat`` and run in lockstep);
        ``"search"`` after every search, as Alg. 1 is written; ``"iteration"`` once per iteration.
    :param learn_values: False keeps ``Q-hat = 0`` (the paper's ``Q^0``) for the whole run: the
        ablation ``qcp-q0`` that shows what learning adds.
    :param executed_returns: ``n > 0``: every executed team step also becomes a sample of every
        agent, its action the one it executed, its return the ``n``-step discounted reward along
        the executed steps (within the episode) bootstrapped by ``max_a' Q-hat`` after them, so the
        success bonus reaches the states ``n`` steps before it in one relabel; 0 (default): off.
        Not in the paper (docs/algorithm.md, "Where Q-CP's searches lose the task").
    """

    samples: str = "tried"
    target: str = "q_learning"
    refit: str = "step"
    learn_values: bool = True
    executed_returns: int = 0

    def __post_init__(self) -> None:
        check_choice("learning.samples", self.samples, SAMPLES, SAMPLES)
        check_choice("learning.target", self.target, TARGETS, TARGETS)
        check_choice("learning.refit", self.refit, REFITS, REFITS)
        check_positive_int("learning.executed_returns", self.executed_returns, minimum=0)
        if not isinstance(self.learn_values, bool):
            raise ValueError(f"learning.learn_values must be True or False, got {self.learn_values!r}")


@data_class
@dataclass(frozen=True)
class AdmissionConfig(_Config):
    """Q-CP's admissible actions beyond lambda_0 and eps_A (Sec. III-B, step 2a; the rule is
    :class:`~qcp_agents.expansion.QCPAdmissible`).

    :param threshold: ``"range"``: admissible when ``Q-hat >= max - (1 - lambda)(max - min) - delta``
        over the node's actions (scale- and offset-free); ``"max"``: ``Q-hat >= lambda max Q-hat -
        delta``, the paper's formula read literally.
    :param lambda_schedule: how lambda "increases with the number of iterations": ``"quadratic"``,
        ``lambda_max - (lambda_max - lambda_0) / i**2``; ``"harmonic"``, the same with ``i``;
        ``"linear"``, by ``lambda_growth`` per iteration up to ``lambda_max``.
    :param lambda_growth: the linear schedule's step per iteration.
    :param lambda_max: the value lambda grows towards.
    :param random_admission: ``"one"``: with probability eps_A one random inadmissible action is
        admitted at a node; ``"each"``: each inadmissible action is, with that probability.
    :param delta: how "delta ~ sigma^2(Q | s, a)" widens the bar: ``"half-normal"``, ``|z| sigma``;
        ``"variance"``, ``sigma^2`` itself.
    :param prune_from: when Q-hat starts to prune: ``"start"`` (the paper: from the first search);
        ``"success"``, once some robot's data holds a success (a sample whose successor ends the
        task), every action admitted before: a Q-hat that has never seen the task's end knows only
        the shaping (docs/algorithm.md, "What loses the door's failing runs").
    """

    threshold: str = "range"
    lambda_schedule: str = "quadratic"
    lambda_growth: float = 0.01
    lambda_max: float = 1.0
    random_admission: str = "one"
    delta: str = "half-normal"
    prune_from: str = "start"

    def __post_init__(self) -> None:
        check_choice("threshold", self.threshold, THRESHOLDS, THRESHOLDS)
        check_choice("lambda_schedule", self.lambda_schedule, SCHEDULES, SCHEDULES)
        check_positive_float("lambda_growth", self.lambda_growth, allow_zero=True)
        check_probability("lambda_max", self.lambda_max)
        check_choice("random_admission", self.random_admission, RANDOM_ADMISSIONS, RANDOM_ADMISSIONS)
        check_choice("prune_from", self.prune_from, PRUNE_FROM, PRUNE_FROM)
        check_choice("delta", self.delta, DELTAS, DELTAS)


__all__ = ["RolloutConfig", "LearningConfig", "AdmissionConfig"]
