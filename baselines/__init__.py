"""baselines: the comparators of the benchmark behind one factory.

>>> from baselines import make_agent
>>> agent = make_agent("vanilla-uct", gym.make("qcp/CoopNav-3-v0"), seed=0, tensorboard_log="runs/")

Names: "qcp", "vanilla-uct", "random-uct", "td-search" (UCT planners on Q-CP's core), "qcp-q0"
(Q-CP's search with untrained values, an ablation), and the
model-free learners registered in :mod:`baselines.sb3`.
"""

from __future__ import annotations

from baselines.registry import algorithm_names, get_spec, load_agent, make_agent, register
from baselines.uct_baselines import RandomUCT, TDSearch, VanillaUCT
from qcp_agents import QCP


def _planner(cls):
    def build(env, seed=None, tensorboard_log=None, policy="GMMPolicy", **kwargs):
        return cls(policy, env, seed=seed, tensorboard_log=tensorboard_log, **kwargs)

    build.__doc__ = f"Build a {cls.__name__} (keyword arguments: see its class)."
    return build


register("qcp", _planner(QCP), QCP, "Q-CP: UCT with admissible actions from GMR Q-values")
register("qcp-q0", _planner(QCP), QCP, "ablation: Q-CP's search with untrained values (Q-hat = 0)",
         learn_values=False)
register("vanilla-uct", _planner(VanillaUCT), VanillaUCT, "UCT expanding every action")
register("random-uct", _planner(RandomUCT), RandomUCT, "UCT expanding one random action per node")
register("td-search", _planner(TDSearch), TDSearch, "TD-search: epsilon-greedy simulations, no UCB")

import importlib.util

if importlib.util.find_spec("baselines.sb3") is not None:  # the model-free learners: "dqn", "ppo"
    import baselines.sb3  # noqa: F401

__all__ = ["make_agent", "load_agent", "register", "algorithm_names", "get_spec", "VanillaUCT", "RandomUCT",
           "TDSearch", "QCP"]
