"""Do the learned action values rank actions? Agreement of ``argmax_a Q-hat_0(s, a)`` with robot 0's
exact best one-step action (teammates idle, no slip; any of the tied best counts) on held-out
states from the game's start distribution, for each Q-function configuration:

* **ideal** data: uniform start states, every action of robot 0 labelled with its exact one-step
  reward (the best case for any learner);
* **Q-CP's own** data: the aggregated dataset after ``iterations`` iterations of Q-CP with the
  experiment's settings (eval/experiments/paper.yaml), Eq. 1 targets; scored against the exact
  best one-step action and, on held-out starts, against robot 0's action in the team's exact
  *optimal* policy (value iteration, :mod:`qcp_envs.optimal`): whether Q-hat learned the long
  run (on the door: move away from the target, towards the door) and not only the shaping.

The hand-over has continuous joints (no exact optimum) and no idle action (no one-step contrast
with the teammates idle): its Q-hat after the experiment's 5 iterations is scored against the
experiment's stated reference, an untrained vanilla-UCT search with 8x the simulations, on the
states of that search's own episodes from held-out starts; robot 0's reference actions there are
those its search visited at least half as often as its most visited one
(:class:`benchmarks.references.SearchReference`, as :mod:`benchmarks.failure_bench` reads it).

The configurations are the policy's ``inputs`` / ``view`` options (docs/q_functions.md): the
paper's (one GMR per action over the raw team features) against afterstate inputs seen from each
robot, with GMR and with the MLP ensemble. Chance is the mean share of tied-best (or reference)
actions.

    python -m benchmarks.ranking_bench [--quick]
"""

from __future__ import annotations

import numpy as np

from benchmarks._cli import bench_main
from benchmarks.references import make_reference, optimal_first_actions

GAMES = {"qcp/CoopNav-3-v0": "coopnav", "qcp/DoorPassing-v1": "door"}
#: games scored against the experiment's stated reference search instead of an exact optimum
REFERENCE_GAMES = {"qcp/YoubotHandover-v0": "handover"}
#: the paper's number of mixture components per game (Sec. IV-A)
PAPER_K = {"qcp/CoopNav-3-v0": 5, "qcp/DoorPassing-v1": 6, "qcp/YoubotHandover-v0": 5}
#: name -> (policy, policy_kwargs)
CONFIGS = {
    "paper: GMR per action, team features": ("GMMPolicy", {"inputs": "state", "view": "team"}),
    "GMR afterstate, agent view": ("GMMPolicy", {"inputs": "afterstate", "view": "agent"}),
    "MLP per action, team features": ("MlpPolicy", {"inputs": "state", "view": "team"}),
    "MLP afterstate, agent view (default)": ("MlpPolicy", {"inputs": "afterstate", "view": "agent"}),
    "MLP state, agent view (the default where a game has no afterstates)": ("MlpPolicy",
                                                                            {"inputs": "state", "view": "agent"}),
}
#: the configurations a game without afterstates can use
STATE_CONFIGS = [name for name, (_, kwargs) in CONFIGS.items() if kwargs["inputs"] == "state"]


def exact_one_step(game, features: np.ndarray, agent: int = 0) -> np.ndarray:
    """Exact one-step reward of each of ``agent``'s actions with the teammates idle, ``(B, A)``."""
    rows = np.repeat(features, game.n_actions, axis=0)
    joint = np.full((len(rows), game.n_agents), game.idle_action, dtype=np.int64)
    joint[:, agent] = np.tile(np.arange(game.n_actions), len(features))
    return game.dynamics(rows, joint)[1].reshape(len(features), game.n_actions)


def agreement(q_means: np.ndarray, exact: np.ndarray) -> float:
    """Share of rows whose argmax of ``q_means`` is one of the exact best actions."""
    return share_in(exact >= exact.max(axis=1, keepdims=True) - 1e-12, q_means)


def share_in(reference: np.ndarray, q_means: np.ndarray) -> float:
    """Share of rows whose argmax of ``q_means`` is in that row's ``reference`` set ``(B, A)`` bool."""
    return float(reference[np.arange(len(reference)), q_means.argmax(axis=1)].mean())


def chance(exact: np.ndarray) -> float:
    best = exact >= exact.max(axis=1, keepdims=True) - 1e-12
    return float((best.sum(axis=1) / exact.shape[1]).mean())


def make_policy(game, policy: str, kwargs: dict, seed: int, max_components: int):
    from qcp_agents.policies import GMMPolicy, MlpPolicy

    cls = {"GMMPolicy": GMMPolicy, "MlpPolicy": MlpPolicy}[policy]
    extra = {"max_components": max_components} if policy == "GMMPolicy" else {}
    return cls(game.n_agents, game.n_features, game.n_actions, seed=seed, game=game, **kwargs, **extra)


def ideal(env_id: str, config: str, n_train: int, test: np.ndarray, seed: int = 0) -> float:
    """Fit robot 0's Q-function on ``n_train`` uniform states x every action with exact targets."""
    import qcp_envs

    game = qcp_envs.make_model(env_id)
    features = game.features(game.sample_initial_states(np.random.default_rng([seed, 1]), n_train))
    targets = exact_one_step(game, features)
    policy_name, kwargs = CONFIGS[config]
    policy = make_policy(game, policy_name, kwargs, seed, max_components=PAPER_K[env_id])
    actions = np.tile(np.arange(game.n_actions), n_train)
    policy.fit(0, np.repeat(features, game.n_actions, axis=0), actions, targets.reshape(-1))
    return agreement(policy.q_values(0, test)[0], exact_one_step(game, test))


def _settings(env_id: str) -> tuple[dict, int]:
    from eval.configs import PAPER_CONFIG, algorithm_settings, load_experiment

    config = load_experiment(PAPER_CONFIG)
    s = algorithm_settings(config, {**GAMES, **REFERENCE_GAMES}[env_id], "qcp")
    return dict(s["hyperparameters"]), int(s["iterations"])


#: held-out starts scored against the exact optimal policy (one value iteration per target layout,
#: about a second each on CoopNav-3)
OPTIMAL_STATES = 100
#: held-out starts whose reference episodes give the hand-over's scored states
REFERENCE_EPISODES = 2


def trained_agent(env_id: str, config: str, iterations: int, seed: int = 0):
    """Q-CP after ``iterations`` iterations of the experiment's settings, with this Q-function configuration."""
    import gymnasium as gym

    import qcp_envs  # noqa: F401
    from baselines import make_agent

    hyper, _ = _settings(env_id)
    policy_name, kwargs = CONFIGS[config]
    hyper["policy"] = policy_name
    hyper["policy_kwargs"] = {**hyper.get("policy_kwargs", {}),  # the experiment's (e.g. the hand-over's support)
                              **({"max_components": PAPER_K[env_id]} if policy_name == "GMMPolicy" else {}), **kwargs}
    agent = make_agent("qcp", gym.make(env_id), seed=seed, **hyper)
    agent.learn(iterations * agent.policy_steps)
    return agent


def own_data(env_id: str, config: str, iterations: int, test: np.ndarray, optimal: np.ndarray,
             seed: int = 0) -> tuple[float, float, int]:
    """Agreement of robot 0's Q-hat after ``iterations`` iterations of Q-CP (the experiment's
    settings, this Q-function configuration) with the exact one-step best action and with the
    optimal policy's action (on the first ``len(optimal)`` rows of ``test``), and the size of its
    aggregated dataset."""
    agent = trained_agent(env_id, config, iterations, seed)
    q = agent.policy.q_values(0, test)[0]
    return agreement(q, exact_one_step(agent.game, test)), share_in(optimal, q[:len(optimal)]), len(agent.datasets[0])


def reference_states(env_id: str, episodes: int, max_steps: int | None = None, seed: int = 12345):
    """``(features (B, F), reference (B, A) bool, name)``: the states of the experiment's stated
    reference search's own episodes from ``episodes`` held-out starts (at most ``max_steps`` each),
    with robot 0's reference actions at each."""
    import gymnasium as gym

    import qcp_envs
    from eval.configs import PAPER_CONFIG, load_experiment

    config = load_experiment(PAPER_CONFIG)
    game = qcp_envs.make_model(env_id)
    reference = make_reference(config, REFERENCE_GAMES[env_id], game)
    env = gym.make(env_id)
    rng = np.random.default_rng([seed, 2])
    features, sets = [], []
    for episode in range(episodes):
        env.reset(seed=seed + episode)
        done, t = False, 0
        while not done and (max_steps is None or t < max_steps):
            state = env.unwrapped.state
            robots, results = reference.search(state, rng)
            sets.append(robots[0])
            features.append(game.features(state[None])[0])
            _, _, terminated, truncated, _ = env.step(np.array([r.root_action for r in results], dtype=np.int64))
            done, t = terminated or truncated, t + 1
    env.close()
    return np.array(features), np.array(sets), reference.name


def run(quick: bool = False) -> list[dict]:
    import qcp_envs

    sizes = (500,) if quick else (500, 2000, 10000)
    iterations = 3 if quick else 10
    games = ["qcp/CoopNav-3-v0"] if quick else list(GAMES)
    rows = []
    for env_id in games:
        game = qcp_envs.make_model(env_id)
        test = game.features(game.sample_initial_states(np.random.default_rng(12345), 500 if quick else 2000))
        base = chance(exact_one_step(game, test))
        optimal = optimal_first_actions(game, test[:(20 if quick else OPTIMAL_STATES)])
        for config in CONFIGS:
            row = {"bench": "ranking", "env": env_id, "q-function": config, "chance": base,
                   "chance vs optimal": float(optimal.mean())}
            for n in sizes:
                row[f"ideal, {n} states"] = ideal(env_id, config, n, test)
            own, vs_optimal, samples = own_data(env_id, config, iterations, test, optimal)
            row[f"own data, {iterations} it."], row["own data vs optimal action"], row["own samples"] = (
                own, vs_optimal, samples)
            rows.append(row)
            print(row, flush=True)
    for env_id in ([] if quick else list(REFERENCE_GAMES)):
        _, iterations_of_record = _settings(env_id)
        features, reference, name = reference_states(env_id, episodes=REFERENCE_EPISODES)
        sharp = reference.mean(axis=1) <= 0.5  # states where the reference rules out half the actions
        for config in STATE_CONFIGS:  # no afterstates on the hand-over's continuous joints
            agent = trained_agent(env_id, config, min(iterations, iterations_of_record))
            q = agent.policy.q_values(0, features)[0]
            row = {"bench": "ranking against the stated reference", "env": env_id, "q-function": config,
                   "reference": name, "states": len(features), "chance": float(reference.mean()),
                   "iterations": agent.iteration, "own data vs reference": share_in(reference, q),
                   "sharp states": int(sharp.sum()),
                   "chance, sharp states": float(reference[sharp].mean()) if sharp.any() else float("nan"),
                   "own data vs reference, sharp states": share_in(reference[sharp], q[sharp]) if sharp.any()
                   else float("nan"), "own samples": len(agent.datasets[0])}
            rows.append(row)
            print(row, flush=True)
    return rows


def print_table(rows: list[dict]) -> None:
    from benchmarks._cli import markdown_tables

    markdown_tables(rows)


def main(argv=None) -> None:
    bench_main(__doc__, run, print_table, argv)


if __name__ == "__main__":
    main()
