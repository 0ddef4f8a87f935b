"""The command line every benchmark module shares: ``python -m benchmarks.<module> [--quick]``."""

from __future__ import annotations

import argparse
import contextlib
import time
from typing import Callable, Iterator


def run_in_tree(tree: str, code: str, args: dict, timeout: float, env: dict | None = None) -> dict:
    """Run ``code`` (a child script that prints ``RESULT <json>``, the json naming the package
    ``file`` it imported) in a fresh process on checkout ``tree``, one BLAS thread, with ``args``
    as its one argument (and ``env`` added to its environment); its result. Fails when the child
    fails or imported another tree's package (an editable install can shadow ``PYTHONPATH``)."""
    import json
    import os
    import subprocess
    import sys

    environ = {**os.environ, "PYTHONPATH": tree, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
               "MKL_NUM_THREADS": "1", **(env or {})}
    proc = subprocess.run([sys.executable, "-c", code, json.dumps(args)], cwd=tree, env=environ,
                          capture_output=True, text=True, timeout=timeout)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"the child in {tree} failed:\n{proc.stderr[-2000:]}")
    result = json.loads(lines[-1][len("RESULT "):])
    if not os.path.realpath(result["file"]).startswith(os.path.realpath(tree)):
        raise RuntimeError(f"the child in {tree} imported {result['file']}, not that tree's package")
    return result


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """BLAS and torch on one thread for the block: the compiled kernels run on one core, so their
    Python and library peers get one too (on a shared 2-core machine a second BLAS thread also
    competes with the other processes, which makes the peer's times swing)."""
    import torch
    from threadpoolctl import threadpool_limits

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):
            yield
    finally:
        torch.set_num_threads(old)


def bench_main(doc: str, run: Callable[[bool], list], print_table: Callable[[list], None], argv=None,
               quick_help: str = "the small, fast version") -> None:
    parser = argparse.ArgumentParser(description=doc.strip().splitlines()[0])
    parser.add_argument("--quick", action="store_true", help=quick_help)
    args = parser.parse_args(argv)
    start = time.perf_counter()
    print_table(run(args.quick))
    print(f"\n(total {time.perf_counter() - start:.1f} s)")


def format_value(v) -> str:
    """A table cell: floats to 4 significant digits (large ones with separators), lists shortened."""
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e5 else f"{v:,.0f}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(format_value(x) for x in v[:8]) + (", ..." if len(v) > 8 else "") + "]"
    return str(v)


def markdown_tables(rows: list[dict], exclude: tuple[str, ...] = ()) -> None:
    """One markdown table per ``row["bench"]``, every other key a column (except ``exclude``)."""
    for bench in dict.fromkeys(r.get("bench", "") for r in rows):
        sub = [r for r in rows if r.get("bench", "") == bench]
        cols = [c for c in dict.fromkeys(k for r in sub for k in r) if c != "bench" and c not in exclude]
        print(f"\n{bench}\n")
        print("| " + " | ".join(cols) + " |")
        print("| " + " | ".join("---" for _ in cols) + " |")
        for r in sub:
            print("| " + " | ".join(format_value(r.get(c, "")) for c in cols) + " |")
