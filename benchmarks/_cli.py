"""The command line every benchmark module shares: ``python -m benchmarks.<module> [--quick]``."""

from __future__ import annotations

import argparse
import time
from typing import Callable


def bench_main(doc: str, run: Callable[[bool], list], print_table: Callable[[list], None], argv=None,
               quick_help: str = "the small, fast version") -> None:
    parser = argparse.ArgumentParser(description=doc.strip().splitlines()[0])
    parser.add_argument("--quick", action="store_true", help=quick_help)
    args = parser.parse_args(argv)
    start = time.perf_counter()
    print_table(run(args.quick))
    print(f"\n(total {time.perf_counter() - start:.1f} s)")
