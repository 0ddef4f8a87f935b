"""``python -m eval`` / ``qcp-eval``: the paper's experiment and its report.

    python -m eval paper --quick --out results/quick      # CI-sized, < 2 minutes on 2 cores
    python -m eval paper --out results/paper               # the run of record: 20 evaluation seeds
    python -m eval paper --seed-set tuning --out results/t # the same on the tuning seeds
    python -m eval paper --all --workers 2                 # + the config's extra_algorithms, if any
    python -m eval paper --backend ray --address auto      # on a running Ray cluster
    python -m eval report --out results/paper              # figures / tables / claims from existing CSVs
    python -m eval publish --out results/paper             # its small outputs into docs/results/
    python -m eval list                                    # games and algorithms

An interrupted sweep resumes where it stopped when run again with the same arguments.
"""

from __future__ import annotations

import argparse
import errno
import json
import os
import pathlib
import sys
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # one thread per run
    os.environ.setdefault(_var, "1")

from eval.cli import OneLineErrorParser, command_name  # noqa: E402
from eval.configs import (PAPER_CONFIG, SEED_SETS, ConfigError, apply_experiment_sets,  # noqa: E402
                          check_experiment, describe_seeds, limit_seeds, load_experiment, packaged_configs,
                          run_seed_set, run_seeds)


def _parser() -> argparse.ArgumentParser:
    p = OneLineErrorParser(prog=command_name("eval", "qcp-eval"), description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("--config", default="paper", help="experiment file, or the name of a packaged one "
                       f"({', '.join(packaged_configs())}; default: paper)")
        q.add_argument("--quick", action="store_true", help="merge the config's quick: section (CI-sized run)")
        q.add_argument("--all", action="store_true", help="add the config's extra_algorithms that are "
                       "registered in baselines (paper.yaml has none: qcp-paper is in its algorithms)")
        q.add_argument("--out", default=None, help="output folder (default: results/paper or results/quick)")
        q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="override the experiment config, e.g. --set seeds=3 "
                            "--set games.coopnav.planner.n_simulations=16 (repeatable)")
        q.add_argument("--games", nargs="+", default=None, help="only these games (keys of the config's games:)")
        q.add_argument("--algos", nargs="+", default=None, help="only these algorithms")
        q.add_argument("--seed-set", choices=SEED_SETS, default=None,
                       help="the experiment file's seed set to run: evaluation (the run of record, the default) "
                            "or tuning (the seeds settings are chosen on)")
        q.add_argument("--seeds", type=int, default=None, metavar="N",
                       help="only the first N seeds of the set (default: all of them)")
        q.add_argument("--smooth", type=_iterations, default=1, metavar="K",
                       help="figures: average each seed's reward curve over its last K iterations (default 1: none)")

    paper = sub.add_parser("paper", help="run the paper's experiment and write the report")
    common(paper)
    paper.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                       help="parallel runs (local processes, or Ray CPUs of a local cluster); 1 = in-process")
    paper.add_argument("--backend", choices=["local", "ray"], default="local")
    paper.add_argument("--address", default=None, help="Ray cluster address (default: start a local one)")
    paper.add_argument("--max-retries", type=int, default=3, help="Ray: retries of a run whose worker died")
    paper.add_argument("--no-tensorboard", action="store_true", help="do not write TensorBoard logs")
    paper.add_argument("--no-progress", action="store_true", help="no progress bar")

    report = sub.add_parser("report", help="figures, table and claims from the CSVs of an earlier run")
    common(report)
    publish = sub.add_parser("publish", help="copy a finished run's small outputs (tables, claims, per-seed table, "
                             "figures, experiment.json) into a folder of record, e.g. docs/results, and render its "
                             "results.md and claims.md from them")
    publish.add_argument("--out", required=True, help="the finished run's folder (python -m eval paper --out ...)")
    publish.add_argument("--to", default="docs/results", help="the folder of record (default: docs/results)")
    sub.add_parser("list", help="the games and algorithms")
    return p


def _algorithms(config: dict, args) -> list[str]:
    import baselines

    registered = baselines.algorithm_names()
    if args.algos:
        unknown = [a for a in args.algos if a not in registered]
        if unknown:
            raise ConfigError(f"unknown algorithm(s) {unknown}; registered: {registered}")
        return list(args.algos)
    algos = list(config["algorithms"])
    if args.all:
        for a in config.get("extra_algorithms", []):
            if a in registered:
                algos.append(a)
            else:
                print(f"note: {a!r} is not registered in baselines; skipped (registered: {registered})",
                      file=sys.stderr)
        algos += [a for a in registered if a not in algos and a in (config.get("kinds") or {})]
    unknown = [a for a in algos if a not in registered]
    if unknown:
        raise ConfigError(f"the config names algorithm(s) {unknown} that are not registered; registered: {registered}")
    return list(dict.fromkeys(algos))


def _setup(args):
    """The experiment, its output folder, algorithms and runs, all checked: a ConfigError here is
    the only way bad input stops a sweep, and it does so before the first run."""
    import baselines
    from eval.claims import check_claims_config
    from eval.files import check_output_dir
    from eval.runs import check_runs, plan_runs
    from eval.sweep import import_ray
    from eval.reference import check_reference

    if args.command == "report":
        return _setup_report(args)
    config = load_experiment(args.config, quick=args.quick)
    apply_experiment_sets(config, args.set)
    if args.seed_set is not None:
        config["seed_set"] = args.seed_set
    check_experiment(config, baselines.algorithm_names())
    check_claims_config(config)
    if args.seeds is not None:
        if args.seeds < 1:
            raise ConfigError(f"--seeds must be >= 1, got {args.seeds}")
        limit_seeds(config, args.seeds)
    check_reference(config, baselines.algorithm_names())
    algos = _algorithms(config, args)
    out = pathlib.Path(args.out or ("results/quick" if args.quick else "results/paper"))
    if args.command == "paper":
        if args.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {args.workers}")
        if args.backend == "ray":
            try:
                import_ray()
            except RuntimeError as exc:  # says which extra to install
                raise ConfigError(str(exc)) from None
        tb = None if args.no_tensorboard else out / "tensorboard"
        specs = plan_runs(config, algorithms=algos, games=args.games, tensorboard_root=tb)
        check_runs(specs)
        check_output_dir(out, "--out")
    return config, out, algos, specs


#: report options that would describe another experiment than the folder's own
_EXPERIMENT_OPTIONS = ("config", "quick", "all", "set", "games", "algos", "seed_set", "seeds")


def _setup_report(args):
    """``eval report`` reports the run in ``--out``: its experiment is the one its sweep recorded in
    experiment.json (quick or not, seed sets, algorithms), never rebuilt from the command line."""
    import baselines
    from eval.claims import check_claims_config
    from eval.runs import plan_runs

    out = pathlib.Path(args.out or "results/paper")
    record_path = out / "experiment.json"
    if not record_path.is_file():
        raise ConfigError(f"--out {str(out)!r} holds no experiment.json, so it is not the folder of a sweep "
                          "(python -m eval paper --out DIR writes one)")
    from eval.files import read_json

    record = read_json(record_path)  # within the bounds of any JSON the package reads, or a ConfigError naming it
    given = [f"--{o.replace('_', '-')}" for o in _EXPERIMENT_OPTIONS if getattr(args, o, None) not in (None, False, [])
             and not (o == "config" and args.config == "paper")]
    if given:
        print(f"note: eval report reads the experiment from {record_path}; ignoring {' '.join(given)}",
              file=sys.stderr)
    try:  # everything the record decides, checked before a run is read: a damaged one is one line naming it
        if not isinstance(record, dict):
            raise TypeError(f"it holds a {type(record).__name__}, not an experiment record")
        config, algos = record["config"], list(record["algorithms"])
        check_experiment(config, baselines.algorithm_names())
        check_claims_config(config)
        games = record.get("games")  # older records name no games: all of them
        specs = plan_runs(config, algorithms=[a for a in algos if a in baselines.algorithm_names()], games=games)
    except (ValueError, KeyError, TypeError, AttributeError, UnicodeDecodeError, OverflowError) as exc:
        why = " ".join(str(exc).split())  # one line, and a bounded one
        raise ConfigError(f"--out {str(out)!r}: its experiment.json is damaged or of another version "
                          f"({why if len(why) <= 300 else why[:297] + '...'})") from None
    if not any(s.csv_path(out).is_file() for s in specs):
        raise ConfigError(f"--out {str(out)!r} has no run CSVs under runs/ yet (its sweep wrote none)")
    return config, out, algos, specs


def _report(config, out, specs, algos, wall, smooth=1, runs_done=None):
    from eval.claims import check_claims
    from eval.sweep import combine
    from eval.reference import reference_runs
    from eval.report import per_run, write_report

    print(f"report: reading the CSVs of {len(specs)} runs", flush=True)
    frame = combine(specs, out)
    labels = {k: g.get("label", k) for k, g in config["games"].items()}
    final = int(config.get("final_iterations", 5))
    print("report: the games' reference rows", flush=True)
    reference = reference_runs(config, out, games=list(dict.fromkeys(frame["game"])))
    print("report: claims, tables and figures", flush=True)
    results = check_claims(frame, per_run(frame, final), final, config)
    rep = write_report(frame, out, algo_order=algos, labels=labels, final_iterations=final, sweep_wall=wall,
                       claims=results, smooth=smooth, reference=reference, runs_done=runs_done)
    from eval.scaling import write_scaling

    if write_scaling(out, config) is not None:  # a scaling experiment: scaling.csv/json, its figures, its section
        from eval.report import render_report

        render_report(out)
        rep["figures"] = sorted((out / "figures").glob("*.png"))
    print()
    print(rep["table"])
    for r in results:
        print(f"[{r['verdict']:>13}] {r.get('game', r['env'])}: {r['claim']}")
    print(f"\nwrote {out}/metrics.csv, {out}/results.md, {out}/claims.md, {out}/claims.json, {out}/per_seed.csv, "
          f"{len(rep['figures'])} figures in {out}/figures/")
    return results


def _publish(parser: argparse.ArgumentParser, out: pathlib.Path, to: pathlib.Path) -> int:
    """Copy the small outputs of the run in ``out`` into ``to`` (replacing what was there) and
    render results.md and claims.md from them, so every table in the folder of record is one the
    run wrote (eval.report.render_report)."""
    from eval.files import atomic_write_bytes
    from eval.configs import describe_seeds
    from eval.ledger import LEDGER, check_publishable, record_spent
    from eval.report import OPTIONAL_OUTPUTS, SMALL_OUTPUTS, render_report

    missing = [name for name in SMALL_OUTPUTS if not (out / name).is_file()]
    if missing:
        parser.error(f"--out {str(out)!r} is not a finished run: it has no {', '.join(missing)} "
                     "(python -m eval paper --out ... writes them)")
    from eval.files import read_json

    try:
        experiment = read_json(out / "experiment.json")
    except ConfigError as exc:
        parser.error(str(exc))
    if not isinstance(experiment, dict):
        parser.error(f"{str(out / 'experiment.json')!r} is not an experiment record (a JSON object)")
    if experiment.get("quick"):
        print(f"note: {out} is a --quick run; its reports say so in their first line", file=sys.stderr)
    try:
        check_publishable(experiment, to)  # evaluation seeds are spent once (eval/ledger.py)
    except ConfigError as exc:
        parser.error(str(exc))
    import pandas as pd
    from eval.report import runs_left_out

    left_out = runs_left_out(experiment, pd.read_csv(out / "per_seed.csv"))
    if left_out:
        parser.error(f"--out {str(out)!r} has {len(left_out)} of its {experiment['runs']} planned runs missing from its "
                     f"report ({', '.join(left_out[:5])}{' ...' if len(left_out) > 5 else ''}): run "
                     f"`python -m eval paper --out {out}` again to redo them, then publish")
    figures = sorted((out / "figures").glob("*.png"))
    if to.exists():
        for old in [*(to / name for name in (*SMALL_OUTPUTS, *OPTIONAL_OUTPUTS, "results.md", "claims.md")),
                    *(to / "figures").glob("*.png")]:
            old.unlink(missing_ok=True)
    optional = [out / name for name in OPTIONAL_OUTPUTS if (out / name).is_file()]
    for path in [*(out / name for name in SMALL_OUTPUTS), *optional, *figures]:
        atomic_write_bytes(to / path.relative_to(out), path.read_bytes())
    render_report(to)
    if record_spent(experiment, to, time.strftime("%Y-%m-%d")):
        print(f"evaluation seeds {describe_seeds(experiment['run_seeds'])} are now spent ({to / LEDGER}): the next "
              "changed experiment needs a fresh evaluation set")
    print(f"published {out} -> {to}: {', '.join(SMALL_OUTPUTS)}, results.md, claims.md, {len(figures)} figures")
    return 0


def _iterations(text: str) -> int:
    """argparse type of --smooth: a whole number of iterations >= 1."""
    if not text.strip().isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number of iterations >= 1, got {text!r}")
    return int(text)


def _experiment_record(config, algos, specs, quick) -> dict:
    """experiment.json: the resolved experiment and what produced it (package versions, git commit)."""
    from eval.provenance import provenance

    return {"config": config, "algorithms": algos, "games": list(dict.fromkeys(s.game for s in specs)),
            "runs": len(specs), "quick": quick,
            "seed_set": run_seed_set(config), "run_seeds": run_seeds(config), **provenance()}


def _terminate_on_sigterm() -> None:
    """SIGTERM ends the sweep like Ctrl-C: running workers are stopped, finished runs are kept."""
    import signal

    def handler(signum, frame):
        raise KeyboardInterrupt(f"signal {signum}")

    try:
        return signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread (e.g. called from a test thread)
        return None


def main(argv: list[str] | None = None) -> int:
    from eval.interrupts import first_ctrl_c_only

    with first_ctrl_c_only():  # a sweep stops at the first Ctrl-C, keeping its finished runs
        return _main(argv)


def _main(argv: list[str] | None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command == "list":
        import baselines
        import qcp_envs

        config = load_experiment(PAPER_CONFIG)
        print("games:", ", ".join(f"{k} ({g['env']}, {g['iterations']} iterations)" for k, g in config["games"].items()))
        print("registered algorithms:", ", ".join(baselines.algorithm_names()))
        print("gymnasium ids:", ", ".join(qcp_envs.GAMES))
        print("packaged configs (--config NAME):", ", ".join(packaged_configs()))
        return 0
    if args.command == "publish":
        return _publish(parser, pathlib.Path(args.out), pathlib.Path(args.to))
    if args.command == "paper" and args.backend == "local" and args.workers > 1:
        from eval.sweep import start_worker_server

        start_worker_server()  # the workers' imports run beside the checks below
    try:
        config, out, algos, specs = _setup(args)
    except ConfigError as exc:
        parser.error(str(exc))
    from eval.sweep import FolderLock

    try:
        with FolderLock(out, "sweep" if args.command == "paper" else "report"):
            return _run(args, config, out, algos, specs)
    except ConfigError as exc:  # the folder is another sweep's
        parser.error(str(exc))
    except KeyboardInterrupt:
        print(f"interrupted: the finished runs are kept in {out}; run the same command again to resume",
              file=sys.stderr)
        return 130
    except OSError as exc:
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):  # atomic writes: nothing was left half-written
            print(f"python -m eval: error: no space left on the device writing {exc.filename or 'a file'}; "
                  "free some space and run the same command again (finished runs are kept)", file=sys.stderr)
            return 2
        raise


def _run(args, config, out, algos, specs) -> int:
    from eval.files import atomic_write_text, remove_stale_temp_files
    from eval.sweep import run_sweep

    wall = runs_done = None
    if args.command == "paper":
        atomic_write_text(out / "experiment.json", json.dumps(
            _experiment_record(config, algos, specs, args.quick), indent=2,
            default=str) + "\n")
        print(f"{len(specs)} runs ({len({s.game for s in specs})} games x {len(algos)} algorithms x "
              f"{len({s.seed for s in specs})} {run_seed_set(config)} seeds {describe_seeds(run_seeds(config))}) "
              f"-> {out}  [backend {args.backend}, {args.workers} workers]")
        from eval.scaling import is_scaling, warm_search

        if is_scaling(config) and specs:  # the compile must not be in a run's CPU seconds
            print("compiling the planners' search once before the runs (cached on disk; seconds when it is)",
                  flush=True)
            warm_search(specs)
        t0 = time.perf_counter()
        previous = _terminate_on_sigterm()
        try:
            sweep = run_sweep(specs, out, backend=args.backend, workers=args.workers, address=args.address,
                              progress=not args.no_progress, max_retries=args.max_retries)
        finally:
            if previous is not None:
                import signal

                signal.signal(signal.SIGTERM, previous)
        wall = time.perf_counter() - t0
        print(f"ran {len(sweep['done'])} runs, skipped {len(sweep['skipped'])} complete ones, in {wall:.1f} s")
        runs_done = len(sweep["done"])
    else:
        remove_stale_temp_files(out)  # of a report that was killed
    _report(config, out, specs, algos, wall, smooth=args.smooth, runs_done=runs_done)
    return 0


if __name__ == "__main__":
    sys.exit(main())
