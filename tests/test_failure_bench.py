"""The diagnosis of a run's searched episodes (benchmarks.failure_bench): it replays the run's own
episodes (the same success as the sweep's plan_success_rate) and its per-step verdicts follow from
what the search's root recorded."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks import failure_bench, references
from eval.configs import load_experiment
from eval.runs import plan_runs, run_one


@pytest.fixture(scope="module")
def quick_door():
    config = load_experiment("paper", quick=True)
    (spec,) = plan_runs(config, algorithms=["qcp"], games=["door"], seeds=[0])
    return config, spec


def test_the_diagnosis_replays_the_runs_searched_episodes(quick_door):
    config, spec = quick_door
    import qcp_envs

    reference = failure_bench.make_reference(config, "door", qcp_envs.make_model(spec.env))
    run = failure_bench.diagnose_run(spec, reference)
    swept = run_one(spec)["records"][-1]
    assert run["episodes"] == spec.plan_episodes and run["plan_success"] == swept["plan_success_rate"]
    steps = run["steps"]
    assert len(steps) == 2 * sum(1 for s in steps if s["agent"] == 0)  # a record per robot per step
    for s in steps:
        assert s["admitted"] == bool(set(s["reference"]) & set(s["admissible"]))
        assert s["chosen"] == (s["action"] in s["reference"]) and (s["cause"] == "ok") == s["chosen"]
        assert s["cause"] != "pruned" or not s["admitted"]
        assert 1 <= s["rank"] <= 5 and s["data_distance"] >= 0
    bound = run["data_bound"]  # the door has an exact optimum: what the run's data supports is measured
    assert bound["data_states"] >= 1 and all(0.0 <= bound[k] <= 1.0 for k in ("qhat_optimal", "fixed_point_optimal",
                                                                             "fit"))
    summary = run["summary"]
    assert summary["robot_steps"] == len(steps)
    np.testing.assert_allclose(summary["chosen_ref"] + sum(summary[f"miss_{c}"] for c in ("pruned", "teammates",
                                                                                          "values")), 1.0)


def test_the_exact_reference_holds_each_robots_part_of_the_optimal_joint_action():
    import qcp_envs

    game = qcp_envs.make_model("qcp/DoorPassing-v1")
    reference = references.ExactReference(game, gamma=0.8)
    for state in game.sample_initial_states(np.random.default_rng(0), 5):
        sets = reference.actions(state, np.random.default_rng(0))
        joint = reference.optimal(state)  # the optimal policy's own joint action
        assert sets.shape == (game.n_agents, game.n_actions)
        assert all(sets[j, joint[j]] for j in range(game.n_agents))
        assert not sets.all()  # the door's starts have actions that are not optimal


def test_the_hand_overs_ranking_is_scored_on_the_reference_searchs_own_episode():
    """benchmarks.ranking_bench scores the hand-over (no exact optimum) on the states the stated
    reference search visits, each with the actions that search visited most."""
    from benchmarks import ranking_bench

    features, sets, name = ranking_bench.reference_states("qcp/YoubotHandover-v0", episodes=1, max_steps=3)
    assert features.shape == (3, 5) and sets.shape == (3, 10) and "256 simulations" in name
    assert sets.any(axis=1).all()  # the most visited action is always in the set
    q = np.where(sets, 1.0, 0.0) + 0.01 * np.arange(10)  # greedy on a reference action at every state
    off = np.where(sets, 0.0, 1.0)  # greedy off the set wherever an action lies outside it
    assert ranking_bench.share_in(sets, q) == 1.0
    assert ranking_bench.share_in(sets, off) == sets.all(axis=1).mean()
    again = ranking_bench.reference_states("qcp/YoubotHandover-v0", episodes=1, max_steps=3)
    np.testing.assert_array_equal(again[1], sets)  # the same seed, the same states and sets


def test_the_fixed_point_solves_eq1_exactly_on_the_data():
    """Two states of the door's model, two sampled actions each: from s0, action 1 moves to s1
    (reward 0) and action 0 stays (0.1); from s1, action 1 succeeds (reward 1, absorbing: worth
    1 / (1 - gamma) = 5) and action 0 returns to s0. With gamma = 0.8: Q(s1, 1) = 5, Q(s0, 1) =
    0.8 x 5 = 4, V(s0) = 4, Q(s0, 0) = 0.1 + 0.8 x 4 = 3.3, Q(s1, 0) = 0.8 x 4 = 3.2."""
    import gymnasium as gym

    import baselines
    import qcp_envs  # noqa: F401
    from qcp_agents.dataset import AggregatedDataset

    env = gym.make("qcp/DoorPassing-v1")
    agent = baselines.make_agent("qcp", env, seed=0, gamma=0.8)
    s0, s1 = agent.game.sample_initial_states(np.random.default_rng(0), 2)
    data = AggregatedDataset(agent.game.state_dim)
    # each transition twice, and one extra of (s0, 0) that is identical: the means do not move
    for _ in range(2):
        data.extend(0, features=np.stack([s0, s0, s1, s1]), actions=np.array([1, 0, 1, 0]),
                    rewards=np.array([0.0, 0.1, 1.0, 0.0]), next_features=np.stack([s1, s0, s1, s0]),
                    next_terminal=np.array([False, False, True, False]), search_values=np.zeros(4),
                    targets=np.zeros(4))
    agent.datasets[0] = data
    keys, q, sampled = failure_bench.fixed_point(agent, 0)
    rows = [keys[s0.tobytes()], keys[s1.tobytes()]]
    np.testing.assert_allclose(q[rows][:, :2], [[3.3, 4.0], [3.2, 5.0]], atol=1e-8)
    assert sampled[rows][:, :2].all() and not sampled[rows][:, 2:].any()
    env.close()


def test_the_swaps_start_from_the_runs_own_searched_success(quick_door):
    """--swap: the unswapped entries are the sweep's own plan_success_rate of each run, and every
    swap is a success rate over the same episodes."""
    config, spec = quick_door
    (peer,) = plan_runs(config, algorithms=["vanilla-uct"], games=["door"], seeds=[0])
    out = failure_bench.counterfactuals(spec, peer)
    assert out["own"] == run_one(spec)["records"][-1]["plan_success_rate"]
    assert out["peer"] == run_one(peer)["records"][-1]["plan_success_rate"]
    assert set(out) == {"own", "peer", "every_action", "every_action_random_rollouts", "peer_q_hat",
                        "peer_search_own_q_hat"}
    assert all(v * spec.plan_episodes == round(v * spec.plan_episodes) and 0.0 <= v <= 1.0 for v in out.values())
