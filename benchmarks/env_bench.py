"""Env steps per second through the PettingZoo parallel API (random actions) for each game, next to
mpe2's ``simple_spread_v4.parallel_env(N=3)`` (v3 before mpe2 1.2) measured in the same run, the batched model's
agent-steps per second, and the Gymnasium vector env (``vectorization_mode="vector_entry_point"``)
next to Gymnasium's ``SyncVectorEnv`` of the same id.

    python -m benchmarks.env_bench [--quick]
"""

from __future__ import annotations

import importlib
import time

import numpy as np

import qcp_envs
from benchmarks._cli import bench_main


def parallel_steps_per_second(make, seconds: float) -> float:
    """Random-action steps/s through ``env.step(actions_dict)``, resets included (after one
    untimed step: compiled kernels load or compile on first use)."""
    env = make()
    env.reset(seed=0)
    spaces = {a: env.action_space(a) for a in env.possible_agents}
    for i, a in enumerate(env.possible_agents):
        spaces[a].seed(i)
    env.step({a: spaces[a].sample() for a in env.agents})
    env.reset(seed=0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        if not env.agents:
            env.reset()
        env.step({a: spaces[a].sample() for a in env.agents})
        steps += 1
    rate = steps / (time.perf_counter() - start)
    env.close()
    return rate


def batched_agent_steps_per_second(model, batch: int, seconds: float) -> float:
    """``step_batch`` agent-steps/s on ``batch`` random walks, new random joint actions every call
    (one fixed set would drive every state the same way, e.g. arms into their joint limits)."""
    rng = np.random.default_rng(0)
    states = model.sample_initial_states(rng, batch)
    actions = [rng.integers(0, model.n_actions, size=(batch, model.n_agents)) for _ in range(16)]
    model.step_batch(states, actions[0], rng)  # untimed: compiled kernels load on first use
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        states = model.step_batch(states, actions[calls % len(actions)], rng).states
        calls += 1
    return calls * batch * model.n_agents / (time.perf_counter() - start)


def vector_env_steps_per_second(env_id: str, mode: str, num_envs: int, seconds: float) -> float:
    """Random-action env steps/s (vector steps x ``num_envs``) of ``gym.make_vec``, autoresets included."""
    import gymnasium as gym

    envs = gym.make_vec(env_id, num_envs=num_envs, vectorization_mode=mode)
    envs.reset(seed=0)
    envs.action_space.seed(0)
    actions = [envs.action_space.sample() for _ in range(64)]
    envs.step(actions[0])  # untimed: compiled kernels load on first use
    envs.reset(seed=0)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        envs.step(actions[steps % 64])
        steps += 1
    rate = steps * num_envs / (time.perf_counter() - start)
    envs.close()
    return rate


def simple_spread():
    """mpe2's simple_spread module, the newest version the installed mpe2 has (v4 since mpe2 1.2,
    v3 before), or None without mpe2."""
    for version in ("v4", "v3"):
        try:
            return importlib.import_module(f"mpe2.simple_spread_{version}")
        except ImportError:
            continue
    return None


def run(quick: bool = False) -> list[dict]:
    seconds = 0.5 if quick else 2.0
    rows = []
    spread = simple_spread()
    if spread is not None:
        peer = parallel_steps_per_second(lambda: spread.parallel_env(N=3), seconds)
        name = spread.__name__.rsplit(".", 1)[-1]
        rows.append({"bench": "parallel_api", "env": f"mpe2 {name} (N=3)", "steps_per_s": peer, "ratio": 1.0})
    else:  # the peer is a benchmark-only dependency (extra "bench")
        peer = None
    for env_id, module in qcp_envs.GAMES.items():
        mod = importlib.import_module(module)
        rate = parallel_steps_per_second(mod.parallel_env, seconds)
        rows.append({"bench": "parallel_api", "env": env_id, "steps_per_s": rate,
                     "ratio": rate / peer if peer else float("nan")})
    for env_id in qcp_envs.GAMES:
        model = qcp_envs.make_model(env_id)
        for batch in (1, 1024):
            rate = batched_agent_steps_per_second(model, batch, seconds)
            rows.append({"bench": "batched_model", "env": env_id, "batch": batch, "agent_steps_per_s": rate})
        model.close()
    for env_id in qcp_envs.GAMES:
        for num_envs in (8, 64):
            sync = vector_env_steps_per_second(env_id, "sync", num_envs, seconds)
            batched = vector_env_steps_per_second(env_id, "vector_entry_point", num_envs, seconds)
            rows.append({"bench": "vector_env", "env": env_id, "num_envs": num_envs, "sync_steps_per_s": sync,
                         "batched_steps_per_s": batched, "speed_up": batched / sync})
    return rows


def print_table(rows: list[dict]) -> None:
    print("| bench | env | batch | steps/s | agent-steps/s | x simple_spread |")
    print("| --- | --- | ---: | ---: | ---: | ---: |")
    for r in rows:
        if r["bench"] == "vector_env":
            continue
        print(f"| {r['bench']} | {r['env']} | {r.get('batch', '')} | {r.get('steps_per_s', float('nan')):,.0f} | "
              f"{r.get('agent_steps_per_s', float('nan')):,.0f} | {r.get('ratio', float('nan')):.2f} |")
    print("\n| gymnasium vector env | num_envs | SyncVectorEnv env-steps/s | batched env-steps/s | speed-up |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for r in rows:
        if r["bench"] == "vector_env":
            print(f"| {r['env']} | {r['num_envs']} | {r['sync_steps_per_s']:,.0f} | {r['batched_steps_per_s']:,.0f} | "
                  f"{r['speed_up']:.1f}x |")


def main(argv=None) -> None:
    bench_main(__doc__, run, print_table, argv)


if __name__ == "__main__":
    main()
