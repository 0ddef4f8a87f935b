"""Check a game of your own with the benchmark's agents on it, the way the benchmark's games are
checked:

    from baselines.testing import check_game
    check_game("my/Rendezvous-v0")          # a registered id (import the module that registers it first)

:func:`check_game` runs :func:`qcp_envs.testing.check_game` (the game's API: Gymnasium's and
SB3's env checkers, PettingZoo's API, seed and state tests, the vector env against
``SyncVectorEnv``), then, with ``smoke=True``, a planner (vanilla-UCT) and a learner (PPO) trained
for a few steps on the game, saved, loaded back and asked for the same actions
(:func:`agents_train_save_and_load`), and which search the planners get on the game: for a game
with a compiled kernel (:meth:`Scenario.compiled_kernel`) the kernel against the game's model
(:func:`qcp_envs.kernels.check_kernel`) and the compiled search against the Python search, the
same trees and results on fixed seeds (:func:`compiled_search_is_the_python_search`); for a game
without one, that its planners run the Python search. The game's checks live with the games;
these are here because they need the agents, which are a layer above them.
"""

from __future__ import annotations

import tempfile

import gymnasium as gym
import numpy as np

from baselines.registry import load_agent, make_agent
from qcp_envs import testing as game_testing

#: the name of the agents' check in :func:`check_game`'s list of passed checks
AGENTS_CHECK = "a planner and a learner train, save and load"
#: the name of the search check in that list: the game has a compiled kernel, and the compiled
#: search builds the Python search's trees on it
COMPILED_CHECK = "compiled search: its trees are the Python search's"
#: ... or the game has no compiled kernel: its planners run the Python search
PYTHON_CHECK = "python search: the game has no compiled kernel"


def search_summary(result) -> tuple:
    """What a :class:`~qcp_agents.uct.SearchResult` holds, as plain values to compare two searches
    by: the recommended action, the counts of states and steps, the root's admission, prior,
    visits, values and teammates, the principal variation and the samples (every float exact)."""
    edges = [(e.features.tolist(), e.action, e.reward, e.next_features.tolist(), e.next_terminal, e.value)
             for e in result.samples]
    pv = [(e.features.tolist(), e.action, e.value) for e in result.principal_variation]
    root = result.root
    return (result.root_action, result.expanded_states, result.expanded_keys, result.simulator_steps,
            result.nodes_expanded, root.admissible.tolist(), root.prior.tolist(), root.counts.tolist(),
            root.values.tolist(), root.team_greedy.tolist(), pv, edges, result.visited_keys)


def compiled_search_is_the_python_search(env_id: str, n_states: int = 3) -> bool:
    """Whether planners get the compiled search on ``env_id``; if they do, check it (the kernel
    against the model, then Q-CP's compiled team search against the Python search from
    ``n_states`` initial states after two iterations of learning: the same results, AssertionError
    otherwise) and return True; without a kernel return False."""
    from qcp_agents.compiled_search import CompiledUCTSearch
    from qcp_agents.uct import UCTSearch
    from qcp_envs.kernels import check_kernel

    agent = make_agent("qcp", env_id, seed=0, policy_steps=2, n_simulations=8, rollout={"length": 3},
                       policy_kwargs={"max_steps": 40, "min_steps": 20})
    if agent.game.compiled_kernel() is None:
        assert agent.search_backend == "python", agent.search_backend_note()
        return False
    assert check_kernel(agent.game), f"{type(agent.game).__name__}'s compiled kernel is not its model"
    agent.learn(4)
    iteration = agent.iteration + 1
    compiled = CompiledUCTSearch(agent.game, agent.search_config, agent.rule)
    assert compiled.compiles(agent.policy, iteration), compiled.why_python(agent.policy, iteration)
    python = UCTSearch(agent.game, agent.search_config, agent.rule)
    for i, state in enumerate(agent.game.sample_initial_states(np.random.default_rng(1), n_states)):
        got, expected = ([search_summary(r) for r in search.run_team(state, agent.policy, np.random.default_rng(i),
                                                                     iteration)] for search in (compiled, python))
        for agent_index, (a, b) in enumerate(zip(got, expected)):
            assert a == b, (f"the compiled search differs from the Python search from initial state {i} "
                            f"(agent {agent_index}): the kernel computes something the game's model does not")
    return True


def agents_train_save_and_load(env_id: str) -> None:
    """A planner (vanilla-UCT) and a learner (PPO) train a few steps on ``env_id``, log a history of
    normalized rewards in [0, 1], save, load back and act as before (AssertionError otherwise)."""
    obs = np.stack([gym.make(env_id).reset(seed=s)[0] for s in range(3)])
    with tempfile.TemporaryDirectory() as folder:
        for name, kwargs, steps in (("vanilla-uct", dict(policy_steps=2, n_simulations=4, rollout={"length": 2}), 4),
                                    ("ppo", dict(n_envs=2, n_steps=16, batch_size=32, n_epochs=1, log_every=30), 60)):
            agent = make_agent(name, env_id, seed=0, **kwargs)
            agent.learn(steps)
            assert agent.history and all(0 <= h["normalized_reward"] <= 1 for h in agent.history), name
            act = (lambda a: a.predict(obs, deterministic=True)[0]) if name != "ppo" else (lambda a: a.predict_joint(obs))
            joint = act(agent)
            agent.save(f"{folder}/{name}")
            assert np.array_equal(act(load_agent(name, f"{folder}/{name}", env=env_id)), joint), name


def check_game(env_id: str, smoke: bool = True) -> list[str]:
    """Every check of :func:`qcp_envs.testing.check_game` on the registered game ``env_id``, then
    (``smoke=True``) :func:`agents_train_save_and_load` and the search check
    (:func:`compiled_search_is_the_python_search`); returns the names of the checks, all passed
    (the first failure raises an ``AssertionError`` naming its check). The last name says which
    search the game's planners get: :data:`COMPILED_CHECK` or :data:`PYTHON_CHECK`."""
    if not smoke:
        return game_testing.check_game(env_id)
    compiled: list[bool] = []
    more = [(AGENTS_CHECK, lambda: agents_train_save_and_load(env_id)),
            ("search", lambda: compiled.append(compiled_search_is_the_python_search(env_id)))]
    passed = game_testing.check_game(env_id, more_checks=more)
    passed[-1] = COMPILED_CHECK if compiled[0] else PYTHON_CHECK
    return passed


__all__ = ["check_game", "agents_train_save_and_load", "compiled_search_is_the_python_search", "search_summary",
           "AGENTS_CHECK", "COMPILED_CHECK", "PYTHON_CHECK"]
