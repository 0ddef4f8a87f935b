"""Q-CP: UCT whose admissible actions come from Gaussian-mixture action values (Riccio, Capobianco,
Nardi, ICRA 2018), as an agent with the Stable-Baselines3 surface."""

from __future__ import annotations

from typing import Any

from qcp_agents.planner import UCTPlanner
from qcp_agents.policies import QPolicy
from qcp_agents.expansion import ExpansionRule, QCPAdmissible


class QCP(UCTPlanner):
    """Q-value based Cooperative Planning.

    ``QCP("GMMPolicy", env)`` runs Alg. 1 with the paper's parameters; every parameter of the
    paper is a keyword argument whose default is the paper's value (Sec. IV-A), the others are
    documented in docs/algorithm.md. See :class:`~qcp_agents.planner.UCTPlanner` for the shared
    ones (``n_steps`` T, ``horizon`` H=4, ``n_rollouts`` M=3, ``exploration`` C=0.7,
    ``learning_rate`` alpha=0.2, ``gamma`` = 0.8, ...).

    :param lambda_0: initial admissibility threshold multiplier (paper: 0.5).
    :param lambda_schedule: how lambda "increases with the number of iterations" (the paper does not
        say): ``"quadratic"`` (default), ``lambda_max - (lambda_max - lambda_0) / i**2``;
        ``"harmonic"``, the same with ``i``; ``"linear"``, by ``lambda_growth`` per iteration up to
        ``lambda_max``.
    :param lambda_growth: the linear schedule's step per iteration.
    :param lambda_max: the value lambda grows towards.
    :param eps_admissible: the paper's eps_A (0.3): the probability of a random admission.
    :param random_admission: ``"one"``: with probability ``eps_admissible`` one random inadmissible
        action is admitted at a node; ``"each"``: each inadmissible action is, with that probability
        (the paper's sentence allows both; docs/algorithm.md).
    :param threshold: ``"range"``: admissible when ``Q-hat >= max - (1 - lambda)(max - min) - delta``
        over the node's actions (scale- and offset-free); ``"max"``: ``Q-hat >= lambda max Q-hat -
        delta``, the paper's formula read literally (see docs/algorithm.md).
    :param delta: how "delta ~ sigma^2(Q | s, a)" widens the bar: ``"half-normal"``, ``|z| sigma``
        with ``z ~ N(0, 1)``; ``"variance"``, ``sigma^2`` itself (docs/algorithm.md).

    Example::

        model = QCP("GMMPolicy", gym.make("qcp/CoopNav-3-v0"), seed=0, tensorboard_log="runs/")
        model.learn(total_timesteps=200)
        action, _ = model.predict(obs, deterministic=True)
    """

    def __init__(self, policy: str | type[QPolicy], env, *, lambda_0: float = 0.5, lambda_growth: float = 0.01,
                 lambda_max: float = 1.0, eps_admissible: float = 0.3, threshold: str = "range",
                 lambda_schedule: str = "quadratic", random_admission: str = "one", delta: str = "half-normal",
                 _init_setup_model: bool = True, **kwargs: Any) -> None:
        self.rule_kwargs = dict(lambda_0=lambda_0, lambda_growth=lambda_growth, lambda_max=lambda_max,
                                eps_admissible=eps_admissible, threshold=threshold,
                                lambda_schedule=lambda_schedule, random_admission=random_admission, delta=delta)
        QCPAdmissible(**self.rule_kwargs)  # validate before the expensive set-up
        super().__init__(policy, env, _init_setup_model=_init_setup_model, **kwargs)

    def _make_rule(self) -> ExpansionRule:
        return QCPAdmissible(**self.rule_kwargs)
