"""Q-CP: UCT whose admissible actions come from Gaussian-mixture action values (Riccio, Capobianco,
Nardi, ICRA 2018), as an agent with the Stable-Baselines3 surface."""

from __future__ import annotations

from typing import Any, ClassVar

from qcp_agents.config import AdmissionConfig
from qcp_agents.planner import UCTPlanner
from qcp_agents.policies import QPolicy
from qcp_agents.compiled_search import CompiledUCTSearch
from qcp_agents.expansion import AllActions, ExpansionRule, QCPAdmissible
from qcp_envs.checks import check_probability


class QCP(UCTPlanner):
    """Q-value based Cooperative Planning.

    ``QCP("GMMPolicy", env)`` runs Alg. 1 with the paper's parameters; every parameter of the
    paper is a flat keyword whose default is the paper's value (Sec. IV-A); the settings the paper
    does not name are typed objects (docs/algorithm.md, "The planner's parameters"). See
    :class:`~qcp_agents.planner.UCTPlanner` for the shared ones (``policy_steps`` T, ``horizon``
    H=4, ``n_rollouts`` M=3, ``exploration`` C=0.7, ``alpha`` = 0.2, ``gamma`` = 0.8, ``epsilon``,
    ``rollout``, ``learning``).

    :param lambda_0: initial admissibility threshold multiplier (paper: 0.5).
    :param eps_admissible: the paper's eps_A (0.3): the probability of a random admission.
    :param admission: :class:`~qcp_agents.config.AdmissionConfig` (or a dict of its fields): the
        bar (``threshold``), how lambda grows (``lambda_schedule``, ``lambda_growth``,
        ``lambda_max``), how eps_A admits (``random_admission``), how delta is drawn (``delta``)
        and when Q-hat starts to prune (``prune_from``).

    Example::

        model = QCP("GMMPolicy", gym.make("qcp/CoopNav-3-v0"), seed=0, tensorboard_log="runs/")
        model.learn(total_timesteps=200)
        action, _ = model.predict(obs, deterministic=True)
    """

    def __init__(self, policy: str | type[QPolicy], env, *, lambda_0: float = 0.5, eps_admissible: float = 0.3,
                 admission: AdmissionConfig | dict[str, Any] | None = None, _init_setup_model: bool = True,
                 **kwargs: Any) -> None:
        self.lambda_0 = check_probability("lambda_0", lambda_0)
        self.eps_admissible = check_probability("eps_admissible", eps_admissible)
        self.admission = AdmissionConfig.of(admission, "admission")  # validated before the expensive set-up
        super().__init__(policy, env, _init_setup_model=_init_setup_model, **kwargs)

    def _make_rule(self) -> ExpansionRule:
        settings = self.admission.to_dict()
        settings.pop("prune_from")  # when to prune is the planner's choice of search, not the rule's
        return QCPAdmissible(lambda_0=self.lambda_0, eps_admissible=self.eps_admissible, **settings)

    _NOT_SAVED = (*UCTPlanner._NOT_SAVED, "_unpruned")

    def _active_search(self):
        """With ``admission.prune_from="success"``, a search that admits every action until some
        robot's data holds a success (a sample whose successor ends the task); Q-CP's own after."""
        if self.admission.prune_from == "success" and not any(bool(d.next_terminal.any()) for d in self.datasets):
            if getattr(self, "_unpruned", (None, None))[0] is not self._search:  # built for this search's game
                self._unpruned = (self._search, CompiledUCTSearch(self.game, self.search_config, AllActions()))
            return self._unpruned[1]
        return self._search

    SETTINGS: ClassVar[dict[str, type]] = {**UCTPlanner.SETTINGS, "admission": AdmissionConfig}

    @classmethod
    def _from_format_2(cls, attributes: dict[str, Any], name: Any) -> dict[str, Any]:
        attributes = super()._from_format_2(attributes, name)
        rule = cls._upgrade_format_2(dict(attributes.pop("rule_kwargs")), name)
        attributes["lambda_0"], attributes["eps_admissible"] = rule["lambda_0"], rule["eps_admissible"]
        attributes["admission"] = AdmissionConfig.of(rule.get("admission"), "admission")
        return attributes
