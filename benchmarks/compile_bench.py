"""The cold first compile of the search against another checkout, side by side in one run.

    python -m benchmarks.compile_bench --peer DIR [--algo qcp] [--rounds 3]

Each round starts this tree and the peer at once (one core each), each in a new process with an
empty ``NUMBA_CACHE_DIR``, and times the agent's first ``learn(20)`` on CoopNav-3 in process CPU:
what a user's first run after installing pays. It prints each round, the ratio this tree / peer
per round and its median, and for this tree where the time went: numba's time in LLVM (its
``numba:llvm_lock`` events) and the functions that took longest to compile (``numba:compile``
events, each without the compiles it caused). On this shared machine the absolute times move by
a fifth between runs; the ratio within a round is the figure to compare.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from concurrent.futures import ThreadPoolExecutor

from benchmarks._cli import run_in_tree

CHILD = r"""
import json, sys, time
args = json.loads(sys.argv[1])
from numba.core import event
import baselines

stack, self_times = [], {}


class Compiles(event.Listener):
    def on_start(self, ev):
        stack.append([time.process_time(), 0.0])

    def on_end(self, ev):
        start, inner = stack.pop()
        took = time.process_time() - start
        if stack:
            stack[-1][1] += took
        func = getattr(ev.data.get("dispatcher"), "py_func", None)
        name = f"{func.__module__}.{func.__qualname__}" if func is not None else "?"
        self_times[name] = self_times.get(name, 0.0) + took - inner


agent = baselines.make_agent(args["algo"], args["env"], seed=0)
cpu, wall = time.process_time(), time.perf_counter()
with event.install_timer("numba:llvm_lock", lambda d: None) as llvm, event.install_listener("numba:compile", Compiles()):
    agent.learn(20)
result = {"file": baselines.__file__, "cpu": time.process_time() - cpu, "wall": time.perf_counter() - wall,
          "llvm": llvm.duration, "compile": sum(self_times.values()),
          "top": sorted(self_times.items(), key=lambda kv: -kv[1])[:8]}
print("RESULT " + json.dumps(result))
"""


def cold(tree: str, algo: str, env: str) -> dict:
    """One cold ``learn(20)`` in ``tree`` with an empty numba cache."""
    with tempfile.TemporaryDirectory() as cache:
        return run_in_tree(tree, CHILD, {"algo": algo, "env": env}, timeout=1800, env={"NUMBA_CACHE_DIR": cache})


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("--peer", required=True, help="another checkout (say a git worktree of 240840e)")
    parser.add_argument("--algo", default="qcp", help="the agent (default qcp)")
    parser.add_argument("--env", default="qcp/CoopNav-3-v0", help="the game (default qcp/CoopNav-3-v0)")
    parser.add_argument("--rounds", type=int, default=3, help="side-by-side rounds (default 3)")
    args = parser.parse_args(argv)
    import os

    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    ratios, last = [], None
    print(f"cold first learn(20), {args.algo} on {args.env}: process CPU s (wall s)\n")
    print("| round | this tree | peer | this / peer | this tree in LLVM |")
    print("| --- | ---: | ---: | ---: | ---: |")
    for k in range(args.rounds):
        with ThreadPoolExecutor(2) as pool:
            ours, peer = pool.map(lambda tree: cold(tree, args.algo, args.env), (here, args.peer))
        ratios.append(ours["cpu"] / peer["cpu"])
        print(f"| {k + 1} | {ours['cpu']:.1f} ({ours['wall']:.1f}) | {peer['cpu']:.1f} ({peer['wall']:.1f}) | "
              f"{ratios[-1]:.2f} | {ours['llvm']:.1f} |", flush=True)
        last = ours
    print(f"\nmedian this / peer: {statistics.median(ratios):.2f}")
    print(f"\nthis tree, last round: {last['compile']:.1f} s compiling; the longest (s, without their callees):")
    for name, took in last["top"]:
        print(f"  {took:6.1f}  {name}")


if __name__ == "__main__":
    main()
