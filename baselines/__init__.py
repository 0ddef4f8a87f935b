"""baselines: the comparators of the benchmark behind one factory.

>>> from baselines import make_agent
>>> agent = make_agent("vanilla-uct", gym.make("qcp/CoopNav-3-v0"), seed=0, tensorboard_log="runs/")

Names: "qcp", "vanilla-uct", "random-uct", "td-search" (UCT planners on Q-CP's core), "qcp-q0"
(Q-CP's search with untrained values, an ablation), "qcp-paper" (Q-CP with the paper's GMR and
bar read literally), and the
model-free learners registered in :mod:`baselines.sb3`.
"""

from __future__ import annotations

from baselines.registry import algorithm_names, check_hyperparameter_names, get_spec, load_agent, make_agent, register
from baselines.uct_baselines import RandomUCT, TDSearch, VanillaUCT
from qcp_agents import QCP
from qcp_agents.migration import KEYWORD_MOVES, REMOVED_KEYWORDS, moved_keywords_message
from qcp_agents.planner import UCTPlanner
from qcp_envs.checks import accepted_params


def _planner(name, cls):
    accepted = {"policy"}.union(*(accepted_params(k.__init__, ("env", "_init_setup_model"))
                                  for k in cls.__mro__ if issubclass(k, UCTPlanner)))

    def build(env, seed=None, tensorboard_log=None, policy="MlpPolicy", **kwargs):
        moved = [k for k in kwargs if k in KEYWORD_MOVES or k in REMOVED_KEYWORDS]
        if moved:  # an earlier release's keyword: say where it went
            raise ValueError(moved_keywords_message(f"hyperparameters for {name!r}", moved, accepted - {"policy"}))
        policy_class = cls.policy_aliases.get(policy, policy) if isinstance(policy, str) else policy
        q_function = getattr(policy_class, "q_function_class", None)
        options = None
        if q_function is not None:  # the policy's own options (inputs, view) and its approximator's
            options = accepted_params(q_function.__init__, ("n_features", "n_actions", "seed")) | accepted_params(
                policy_class.__init__, ("n_agents", "n_features", "n_actions", "seed", "game", "q_function_kwargs"))
        check_hyperparameter_names(name, kwargs, accepted, options, getattr(q_function, "__name__", ""))
        return cls(policy, env, seed=seed, tensorboard_log=tensorboard_log, **kwargs)

    build.__doc__ = f"Build a {cls.__name__} (keyword arguments: see its class)."
    return build


register("qcp", _planner("qcp", QCP), QCP, "Q-CP: UCT with admissible actions from learned Q-values")
register("qcp-q0", _planner("qcp-q0", QCP), QCP, "value-free UCT: Q-CP's search with Q-hat = 0 (no prior, "
         "teammates and roll-outs on action 0)", learning={"learn_values": False})
register("qcp-paper", _planner("qcp-paper", QCP), QCP, "Q-CP read literally: the paper's GMR per action over the "
         "team features, the lambda * max bar, each action admitted at random with eps_A",
         policy="GMMPolicy", policy_kwargs={"inputs": "state", "view": "team"},
         admission={"threshold": "max", "lambda_schedule": "linear", "random_admission": "each"})
register("vanilla-uct", _planner("vanilla-uct", VanillaUCT), VanillaUCT, "UCT expanding every action")
register("random-uct", _planner("random-uct", RandomUCT), RandomUCT, "UCT expanding one random action per node")
register("td-search", _planner("td-search", TDSearch), TDSearch, "TD-search: epsilon-greedy simulations, no UCB")

import importlib.util

if importlib.util.find_spec("baselines.sb3") is not None:  # the model-free learners: "dqn", "ppo"
    import baselines.sb3  # noqa: F401

__all__ = ["make_agent", "load_agent", "register", "algorithm_names", "get_spec", "VanillaUCT", "RandomUCT",
           "TDSearch", "QCP"]
