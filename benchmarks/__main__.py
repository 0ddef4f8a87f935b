"""Run the benchmark suite: every module's ``run(quick) -> list[dict]`` and its table.

    python -m benchmarks [--quick] [--only env,gmr,fit,search,refit,ranking,admission] [--out FILE.md]
                         [--peer DIR]

Modules (imported lazily; a missing or broken one is skipped with a message):
``env`` = benchmarks.env_bench, ``gmr`` = benchmarks.gmr_bench, ``fit`` = benchmarks.fit_bench,
``search`` = benchmarks.search_bench, ``refit`` = benchmarks.refit_bench (the refit against the
machine's matmul rate, and with ``--peer DIR`` against another checkout in the same run), ``ranking`` = benchmarks.ranking_bench, ``admission`` =
benchmarks.admission_bench. Each table is printed with the module's ``print_table``
when it has one (a generic markdown table otherwise); ``--out`` also writes the tables, with
the machine (nproc, CPU model, load average) and the command, as markdown.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import inspect
import io
import os
import platform
import sys
import time
import traceback

from benchmarks._cli import markdown_tables

MODULES = {
    "env": "benchmarks.env_bench",
    "gmr": "benchmarks.gmr_bench",
    "fit": "benchmarks.fit_bench",
    "search": "benchmarks.search_bench",
    "refit": "benchmarks.refit_bench",
    "ranking": "benchmarks.ranking_bench",
    "admission": "benchmarks.admission_bench",
}


def machine() -> dict:
    cpu = platform.processor() or "unknown"
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    try:
        load = " ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:  # pragma: no cover - not on Linux
        load = "unknown"
    return {"nproc": os.cpu_count(), "cpu": cpu, "load average (1, 5, 15 min)": load,
            "python": platform.python_version()}


def run_module(name: str, quick: bool, peer: str | None = None) -> tuple[str, float] | None:
    """Run one module; return (its printed table, seconds) or None if skipped."""
    try:
        mod = importlib.import_module(MODULES[name])
    except ImportError as exc:
        print(f"\n[{name}] skipped: {MODULES[name]} cannot be imported ({exc})")
        return None
    if not hasattr(mod, "run"):
        print(f"\n[{name}] skipped: {MODULES[name]} has no run(quick)")
        return None
    start = time.perf_counter()
    try:
        rows = mod.run(quick=quick, peer=peer) if peer and "peer" in inspect.signature(mod.run).parameters \
            else mod.run(quick=quick)
    except Exception:  # noqa: BLE001 - one failing benchmark must not lose the others
        print(f"\n[{name}] failed:\n{traceback.format_exc()}")
        return None
    seconds = time.perf_counter() - start
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        (getattr(mod, "print_table", None) or markdown_tables)(rows)
    return buf.getvalue(), seconds


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer sizes and repeats")
    parser.add_argument("--only", default=",".join(MODULES),
                        help=f"comma-separated subset of {','.join(MODULES)}")
    parser.add_argument("--out", default=None, help="also write the tables as markdown here")
    parser.add_argument("--peer", default=None,
                        help="a checkout to measure against in the same run (the modules that take one: refit)")
    args = parser.parse_args(argv)
    names = [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in MODULES]
    if unknown:
        parser.error(f"unknown benchmark(s) {unknown}; choose from {list(MODULES)}")
    info = machine()
    command = "python -m benchmarks " + " ".join(argv if argv is not None else sys.argv[1:])
    print(f"# {command.strip()}\n" + "".join(f"# {k}: {v}\n" for k, v in info.items()))
    sections = []
    total = time.perf_counter()
    for name in names:
        out = run_module(name, args.quick, args.peer)
        if out is None:
            sections.append((name, "(skipped: see the console output)\n", 0.0))
            continue
        table, seconds = out
        print(f"\n== {name} ({MODULES[name]}, {seconds:.1f} s) ==")
        print(table, end="" if table.endswith("\n") else "\n")
        sections.append((name, table, seconds))
    total = time.perf_counter() - total
    print(f"\n(total {total:.1f} s)")
    if args.out:
        info_end = machine()
        with open(args.out, "w") as f:
            f.write(f"# Benchmarks\n\nCommand: `{command.strip()}` (total {total:.0f} s)\n\n")
            for k, v in info.items():
                f.write(f"- {k}: {v}\n")
            f.write(f"- load average at the end: {info_end['load average (1, 5, 15 min)']}\n")
            for name, table, seconds in sections:
                f.write(f"\n## {name} (`{MODULES[name]}`, {seconds:.1f} s)\n\n{table.strip()}\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
