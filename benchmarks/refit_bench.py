"""The refit against the machine's limit, and against another checkout in the same run.

    python -m benchmarks.refit_bench [--quick] [--peer DIR]

1. **matmul**: this machine's single-thread dense fp32 matmul rate (torch ``bmm`` and numpy
   ``matmul``, one thread each) at a refit's sizes (every member's mini-batch through the hidden
   layer at once, and one member's distinct inputs alone) and at 512 x 512 (the peak).
2. **refit**: one refit of a planner's team policy as after a team step at the experiment's
   CoopNav-3 settings (``eval/experiments/paper.yaml``, ``games.coopnav``): every robot's
   approximator on its whole dataset, warm (the networks of the previous refit), after
   ``iterations`` iterations of that run. Q-CP's (``MlpPolicy``: ``warm_steps`` Adam steps of every
   member) and ``qcp-paper``'s (``GMMPolicy``: EM with the BIC over K = 1..5 per action). Each
   refit row's arithmetic is given as a rate (in the refit's CPU time) and as a fraction of the
   matmul rows: a training step counted as 3x the forward pass's multiply-adds on ``batch_size``
   rows per member (2 flops each), the work of a plain batched implementation.

With ``--peer DIR`` (a checkout of the package, e.g. a worktree at another commit), every refit
row is measured in both trees on the same datasets, in child processes of this run that take
turns (``rounds`` of each, medians): ``x_peer`` is the peer's median time over this tree's, and
``x_peer_cpu`` the same in process CPU time (steadier than wall time on a shared machine). The
datasets are grown once, by this tree, and handed to both children as arrays (npz, no pickles).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from benchmarks._cli import one_thread, run_in_tree

GAME = "coopnav"

# The child: builds the agent at the experiment's settings in its own tree (the current directory
# first on sys.path), refits on the given datasets and prints the seconds of each timed refit.
CHILD = r"""
import json, sys, time
import numpy as np
import gymnasium as gym
import qcp_envs  # noqa: F401
from baselines import make_agent
from eval.configs import algorithm_settings, load_experiment

args = json.loads(sys.argv[1])
settings = algorithm_settings(load_experiment(), args["game"], args["algo"])["hyperparameters"]
agent = make_agent(args["algo"], gym.make(args["env"]), seed=0, **settings)
data = np.load(args["data"], allow_pickle=False)
jobs = [(j, data[f"features{j}"], data[f"actions{j}"], data[f"targets{j}"]) for j in range(int(data["n_agents"]))]
policy = agent.policy
policy.fit_all(jobs)  # from scratch: the first refit of a run
policy.fit_all(jobs)  # warm: what every later refit starts from
seconds, cpu = [], []
for _ in range(args["repeats"]):
    start, start_cpu = time.perf_counter(), time.process_time()
    policy.fit_all(jobs)
    seconds.append(time.perf_counter() - start)
    cpu.append(time.process_time() - start_cpu)
print("RESULT " + json.dumps({"seconds": seconds, "cpu_seconds": cpu, "file": __import__("qcp_agents").__file__}))
"""


def matmul_rows(quick: bool) -> list[dict]:
    """GFLOP/s of one-thread fp32 batched matmuls, torch and numpy, median of repeats."""
    import torch

    sizes = [(15, 128, 32, 32, "a refit's hidden layer: 15 members x 128 rows, 32 -> 32"),
             (1, 29, 32, 32, "one member's distinct inputs: 29 rows, 32 -> 32"),
             (1, 512, 512, 512, "512 x 512 x 512 (the peak)")]
    rows = []
    with one_thread():
        for b, n, k, m, what in sizes:
            rng = np.random.default_rng(0)
            a = rng.standard_normal((b, n, k), dtype=np.float32)
            w = rng.standard_normal((b, k, m), dtype=np.float32)
            out = np.empty((b, n, m), dtype=np.float32)
            ta, tw, tout = torch.from_numpy(a), torch.from_numpy(w), torch.from_numpy(out)
            flops = 2.0 * b * n * k * m
            reps = max(3, int((2e6 if quick else 2e7) / flops))
            for lib, f in (("torch", lambda: torch.bmm(ta, tw, out=tout)),
                           ("numpy", lambda: np.matmul(a, w, out=out))):
                f()
                times = []
                for _ in range(5 if quick else 9):
                    start = time.perf_counter()
                    for _ in range(reps):
                        f()
                    times.append((time.perf_counter() - start) / reps)
                rows.append({"bench": "matmul", "lib": lib, "shape": f"{b}x({n}x{k} @ {k}x{m})", "what": what,
                             "gflop_per_s": flops / float(np.median(times)) / 1e9})
    return rows


def grow_datasets(algo: str, iterations: int, path: str, game: str = GAME) -> dict:
    """Run ``algo`` for ``iterations`` iterations at the experiment's settings of ``game`` (this
    tree; CoopNav-3 unless told) and save its datasets to ``path``; return the sizes, the first
    robot's Q-function, the refit's share of an iteration over the last five and the env id."""
    import gymnasium as gym

    import qcp_envs  # noqa: F401
    from baselines import make_agent
    from eval.configs import algorithm_settings, load_experiment

    config = load_experiment()
    settings = algorithm_settings(config, game, algo)["hyperparameters"]
    agent = make_agent(algo, gym.make(config["games"][game]["env"]), seed=0, **settings)
    agent.learn(agent.policy_steps * iterations)
    arrays = {"n_agents": np.array(len(agent.datasets))}
    for j, d in enumerate(agent.datasets):
        arrays.update({f"features{j}": np.asarray(d.features), f"actions{j}": np.asarray(d.actions),
                       f"targets{j}": np.asarray(d.targets)})
    np.savez(path, **arrays)
    q = agent.policy.q_functions[0]
    history = agent.history[-min(5, len(agent.history)):]
    return {"samples": [len(d) for d in agent.datasets], "q": q,
            "refit_share": sum(h["refit_time"] for h in history) / sum(h["iteration_time"] for h in history),
            "env": config["games"][game]["env"]}


def time_child(tree: str, algo: str, env: str, data: str, repeats: int) -> dict:
    return run_in_tree(tree, CHILD, {"game": GAME, "algo": algo, "env": env, "data": data, "repeats": repeats},
                       timeout=1800)


def refit_rows(quick: bool, peer: str | None = None, matmul: list[dict] | None = None) -> list[dict]:
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    trees = [("this tree", here)] + ([("peer", os.path.abspath(peer))] if peer else [])
    rounds = 2 if quick else 5
    rows = []
    cases = [("qcp", 3 if quick else 10), ("qcp", 40), ("qcp-paper", 3 if quick else 10)] if not quick else \
        [("qcp", 3), ("qcp-paper", 3)]
    with tempfile.TemporaryDirectory() as tmp:
        for algo, iterations in cases:
            path = os.path.join(tmp, f"{algo}-{iterations}.npz")
            grown = grow_datasets(algo, iterations, path)
            repeats = 5 if algo == "qcp-paper" else (5 if quick else 20)
            per_tree: dict[str, list[float]] = {name: [] for name, _ in trees}
            cpu_per_tree: dict[str, list[float]] = {name: [] for name, _ in trees}
            for _ in range(rounds):
                for name, tree in trees:
                    result = time_child(tree, algo, grown["env"], path, repeats)
                    per_tree[name].extend(result["seconds"])
                    cpu_per_tree[name].extend(result["cpu_seconds"])
            q = grown["q"]
            seconds = float(np.median(per_tree["this tree"]))
            row = {"bench": "refit", "algo": algo, "iterations": iterations,
                   "samples_per_robot": "/".join(map(str, grown["samples"])), "ms_per_refit": 1000 * seconds,
                   "cpu_ms_per_refit": 1000 * float(np.median(cpu_per_tree["this tree"])),
                   "refit_share_of_iteration": grown["refit_share"]}
            if hasattr(q, "warm_steps"):
                sizes = (q.n_features, *q.hidden, q.n_actions)
                members = len(grown["samples"]) * q.n_ensemble
                rows_per_step = min(q.batch_size, min(grown["samples"]))
                macs = members * rows_per_step * sum(i * o for i, o in zip(sizes[:-1], sizes[1:]))
                cpu_seconds = row["cpu_ms_per_refit"] / 1000  # the rate in CPU time: steadier on a shared machine
                rate = 2 * 3 * macs * q.warm_steps / cpu_seconds / 1e9
                row.update(members=members, layers="x".join(map(str, sizes)), adam_steps=q.warm_steps,
                           cpu_ms_per_adam_step=1000 * cpu_seconds / q.warm_steps, gflop_per_cpu_s=rate)
                for m in matmul or []:
                    if m["what"].startswith("a refit's") and m["lib"] == "torch":
                        row["vs_torch_matmul_refit_size"] = rate / m["gflop_per_s"]
                    if m["what"].startswith("512") and m["lib"] == "torch":
                        row["vs_torch_matmul_peak"] = rate / m["gflop_per_s"]
            if peer:
                row["peer_ms_per_refit"] = 1000 * float(np.median(per_tree["peer"]))
                row["x_peer"] = row["peer_ms_per_refit"] / row["ms_per_refit"]
                row["peer_cpu_ms_per_refit"] = 1000 * float(np.median(cpu_per_tree["peer"]))
                row["x_peer_cpu"] = row["peer_cpu_ms_per_refit"] / row["cpu_ms_per_refit"]
            rows.append(row)
    return rows


def run(quick: bool = False, peer: str | None = None) -> list[dict]:
    matmul = matmul_rows(quick)
    return matmul + refit_rows(quick, peer, matmul)


def print_table(rows: list[dict]) -> None:
    from benchmarks._cli import markdown_tables

    markdown_tables(rows)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.refit_bench", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer sizes and repeats")
    parser.add_argument("--peer", default=None, help="another checkout to measure the refit rows against")
    args = parser.parse_args(argv)
    print_table(run(args.quick, args.peer))


if __name__ == "__main__":
    main()
