"""qcp_agents: Q-CP and the UCT core it shares with the baselines, with the SB3 agent surface."""

from qcp_agents.config import AdmissionConfig, LearningConfig, RolloutConfig
from qcp_agents.expansion import AllActions, EpsilonGreedySearch, ExpansionRule, OneRandomAction, QCPAdmissible
from qcp_agents.planner import UCTPlanner
from qcp_agents.policies import GMMPolicy, MlpPolicy, QPolicy
from qcp_agents.q_functions import GMRQFunction, MLPQFunction, QFunction
from qcp_agents.qcp import QCP
from qcp_agents.uct import SearchConfig, UCTSearch

__all__ = ["QCP", "UCTPlanner", "GMMPolicy", "MlpPolicy", "QPolicy", "GMRQFunction", "MLPQFunction", "QFunction",
           "ExpansionRule", "QCPAdmissible", "AllActions", "OneRandomAction", "EpsilonGreedySearch", "SearchConfig",
           "UCTSearch", "RolloutConfig", "LearningConfig", "AdmissionConfig"]
