"""How the memory of a long Q-CP run grows: python scripts/memory_profile.py [iterations]

Prints, per iteration, the traced Python heap, the aggregated dataset's bytes and the explored-
states set's size, and at the end the growth per 1,000 aggregated samples.
"""

import gc
import sys
import tracemalloc
import warnings

import gymnasium as gym
import numpy as np

import qcp_envs  # noqa: F401
from qcp_agents import QCP

warnings.filterwarnings("ignore")


def dataset_bytes(agent) -> int:
    return sum(sum(v.nbytes for v in vars(d).values() if isinstance(v, np.ndarray)) for d in agent.datasets)


def main(iterations: int = 12) -> None:
    agent = QCP("GMMPolicy", gym.make("qcp/CoopNav-3-v0"), seed=0, policy_steps=10, n_simulations=16)
    agent.learn(10)
    gc.collect()
    tracemalloc.start()
    rows = []
    for _ in range(iterations):
        agent.learn(10, reset_num_timesteps=False)
        agent.policy.__dict__.pop("_cache", None)  # the bounded cache is not growth
        gc.collect()
        heap, _ = tracemalloc.get_traced_memory()
        samples = sum(len(d) for d in agent.datasets)
        rows.append((agent.iteration, heap, samples, dataset_bytes(agent), len(agent.distinct)))
        print(f"iteration {rows[-1][0]:3d}: heap {heap / 1e6:7.2f} MB, samples {samples:7d}, "
              f"dataset {rows[-1][3] / 1e6:6.2f} MB, explored {rows[-1][4]:6d}")
    (_, h0, s0, d0, e0), (_, h1, s1, d1, e1) = rows[0], rows[-1]
    per_k = (h1 - h0) / max(s1 - s0, 1) * 1000
    print(f"heap growth per 1,000 aggregated samples: {per_k / 1e3:.1f} kB "
          f"(dataset arrays alone: {(d1 - d0) / max(s1 - s0, 1):.0f} B/sample; "
          f"explored states +{e1 - e0} over the same span)")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 12)
