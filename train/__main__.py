"""``python -m train`` / ``qcp-train``: train one agent of the benchmark.

    python -m train --algo qcp --env qcp/DoorPassing-v1 --seed 0 --timesteps 2000 --logdir runs/
    python -m train --algo qcp --env qcp/DoorPassing-v1 --config paper \\
        --set n_simulations=32 --set policy_kwargs.max_components=6
    python -m train ... --resume          # continue from the latest checkpoint of the same run
    python -m train --algo qcp --env mygames.tiny:my/Tiny-v0 ...   # import mygames.tiny (it registers my/Tiny-v0)

Everything of a run lives in ``LOGDIR/NAME/`` (NAME defaults to ``ALGO_GAME_sSEED``):
``config.yaml`` (the resolved hyperparameters), TensorBoard logs (``ALGO_1/``; ``tensorboard
--logdir LOGDIR``), ``checkpoints/ALGO_<steps>_steps.zip`` (every ``--checkpoint-freq`` timesteps,
the newest ``--keep-checkpoints`` kept) and the final ``model.zip``, whose path is printed at the end.
Ctrl-C (any number of them) saves the agent at its last completed iteration, says what it saved
and prints the ``--resume`` command (exit 130); a folder that already holds a run is refused
unless ``--resume`` or ``--overwrite``.

``--config`` takes either a flat mapping of hyperparameters (``--config train_qcp_door``, the packaged
``eval/experiments/train_qcp_door.yaml``) or an experiment file such as ``--config paper``, from which
the game's and algorithm's layers are taken (and the budget, when ``--timesteps`` is not given); a
packaged config is named without its folder, any other file by its path. ``--set KEY=VALUE`` overrides
(dotted keys for nested settings; values are Python / YAML literals).
"""

from __future__ import annotations

import argparse
import errno
import io
import json
import math
import pathlib
import re
import shutil
import signal
import sys
import threading
import time
from typing import Any

from eval.configs import (ConfigError, algorithm_settings, apply_sets, check_experiment, check_file_name, deep_merge,
                          game_key, load_config, load_experiment)
from eval.cli import OneLineErrorParser, command_name
from eval.interrupts import ctrl_c_came, first_ctrl_c_only


def _parser() -> argparse.ArgumentParser:
    p = OneLineErrorParser(prog=command_name("train", "qcp-train"), description="Train one agent of the qcp benchmark.",
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--algo", required=True, help="algorithm name in the baselines factory (python -m eval list)")
    p.add_argument("--env", required=True, help="gymnasium id, e.g. qcp/DoorPassing-v1; MODULE:ID (as in gym.make) "
                   "imports MODULE first, e.g. a game of your own: --env mygames.tiny:my/Tiny-v0")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timesteps", type=int, default=None,
                   help="total timesteps (planners: executed team steps; iterations = timesteps / policy_steps); "
                        "default: the budget of an experiment --config")
    p.add_argument("--logdir", default="runs", help="root of the run folders (default: runs/)")
    p.add_argument("--name", default=None, help="run folder name (default: ALGO_GAME_sSEED)")
    p.add_argument("--config", default=None, help="YAML/TOML file of hyperparameters or an experiment file, or the "
                   "name of a packaged one (paper, scaling, train_qcp_door)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a hyperparameter, e.g. --set n_simulations=32 "
                        "--set policy_kwargs.max_components=6 (repeatable)")
    p.add_argument("--checkpoint-freq", type=int, default=None,
                   help="save a checkpoint every N timesteps (default: a tenth of the budget)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint of this run")
    p.add_argument("--overwrite", action="store_true", help="start afresh in a run folder that holds a run "
                   "(its checkpoints, model and TensorBoard logs are deleted); without it such a folder is refused")
    p.add_argument("--keep-checkpoints", type=int, default=5, metavar="K",
                   help="keep the newest K checkpoints of the run, delete older ones (default 5)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (on a terminal) or progress lines "
                   "(every 5%% of the budget, when the output is a file or a pipe)")
    p.add_argument("--verbose", type=int, default=0)
    return p


def _slug(env_id: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", env_id.split("/")[-1]).strip("-")


def resolve_hyperparameters(args, algorithms: list[str] = ()) -> tuple[dict[str, Any], int | None]:
    """(hyperparameters, timesteps from the config or None) from --config and --set; an experiment
    file is checked whole (:func:`~eval.configs.check_experiment`, ``algorithms`` the registered ones)."""
    hyper: dict[str, Any] = {}
    timesteps = None
    if args.config:
        data = load_config(args.config)
        if "games" in data:  # an experiment file
            config = load_experiment(args.config)
            check_experiment(config, algorithms)
            s = algorithm_settings(config, game_key(config, args.env), args.algo)
            hyper = s["hyperparameters"]
            if s["timesteps"] is not None:
                timesteps = s["timesteps"]
            elif s["iterations"] is not None:
                per = s["timesteps_per_iteration"] or hyper.get("policy_steps")
                timesteps = None if per is None else int(s["iterations"]) * int(per)
        else:
            hyper = deep_merge({}, data)
    apply_sets(hyper, args.set)
    return hyper, timesteps


def load_latest(algo: str, run_dir: pathlib.Path, env) -> tuple[Any, pathlib.Path] | None:
    """(agent, path) of the run's most advanced file that loads: its newest checkpoint that loads
    (a damaged one is reported and skipped) or ``model.zip``, whichever holds more timesteps."""
    import baselines
    from train.checkpoints import checkpoint_steps

    def load(path):
        try:
            return baselines.load_agent(algo, path, env)
        except Exception as exc:  # a damaged or foreign file: say so and try the next one
            print(f"warning: cannot load {path}: {exc}", file=sys.stderr)
            return None

    found = None
    for path in sorted((run_dir / "checkpoints").glob("*_steps.zip"), key=checkpoint_steps, reverse=True):
        agent = load(path)
        if agent is not None:
            found = (agent, path)
            break
    model_path = run_dir / "model.zip"
    if model_path.is_file():
        agent = load(model_path)
        if agent is not None and (found is None or agent.num_timesteps >= found[0].num_timesteps):
            found = (agent, model_path)
    return found


def truncate_tensorboard(folder: pathlib.Path, agent) -> int:
    """Drop from the TensorBoard event files under ``folder`` every scalar logged after the state
    of ``agent`` (loaded from a save; None: nothing was saved), since a killed run logs past its
    last checkpoint, so that the run resumed from that save continues one curve per tag with no
    step logged twice. Each file is rewritten atomically; returns the number of scalars dropped.

    Kept: the benchmark's tags up to the agent's timesteps (team steps), SB3's own tags up to its
    counter, of the reward curves indexed by a count (:data:`qcp_envs.metrics.REWARD_CURVES`:
    simulator transitions, CPU milliseconds, expanded states) the points of the iterations in
    ``agent.history``, and everything that is not a scalar."""
    from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader
    from tensorboard.compat.proto.event_pb2 import Event
    from tensorboard.summary.writer.record_writer import RecordWriter

    from eval.files import atomic_write_bytes
    from qcp_envs.metrics import REWARD_CURVES, TAGS, curve_step

    from train.checkpoints import team_timesteps

    history = (getattr(agent, "history", None) or []) if agent is not None else []
    team = team_timesteps(agent) if agent is not None else 0
    counter = agent.num_timesteps if agent is not None else 0
    points: dict[str, dict[int, int]] = {tag: {} for tag in REWARD_CURVES.values()}
    for h in history:  # how many points each of these curves keeps at each x (as log_iteration wrote it)
        for key, tag in REWARD_CURVES.items():
            if key in h and math.isfinite(float(h[key])):
                x = curve_step(key, h[key])
                points[tag][x] = points[tag].get(x, 0) + 1

    def keep(tag: str, step: int) -> bool:
        if tag not in points:
            return step <= (team if tag in TAGS.values() else counter)
        left = points[tag].get(step, 0)
        points[tag][step] = left - 1
        return left > 0

    dropped = 0
    for path in sorted(pathlib.Path(folder).rglob("events.out.tfevents.*")):  # in the order they were written
        records = list(RawEventFileLoader(str(path)).Load())
        if _damaged_inside(path, records):  # the loader stops at a bad record: rewriting would lose what follows
            print(f"warning: {path} has a damaged record before its end; left as it is (its curves may show "
                  "steps twice after this resume)", file=sys.stderr)
            continue
        buf = io.BytesIO()
        writer, before = RecordWriter(buf), dropped
        for raw in records:
            event = Event.FromString(raw)
            values = list(event.summary.value)
            if values:
                kept = [v for v in values if keep(v.tag, event.step)]
                if len(kept) < len(values):
                    dropped += len(values) - len(kept)
                    if not kept:
                        continue
                    del event.summary.value[:]
                    event.summary.value.extend(kept)
                    raw = event.SerializeToString()
            writer.write(raw)
        if dropped > before:
            atomic_write_bytes(path, buf.getvalue())
    return dropped


def _damaged_inside(path: pathlib.Path, records: list[bytes]) -> bool:
    """True when the event file has bytes after its last readable record that are not one cut
    record (what a kill in the middle of a write leaves, and what a resume may drop), i.e. a
    damaged record with more behind it."""
    import struct

    size = path.stat().st_size
    consumed = sum(len(r) + 16 for r in records)  # TFRecord framing: length 8, crc 4, data, crc 4
    rest = size - consumed
    if rest <= 0:
        return False
    if rest < 12:
        return False  # not even a whole length header: a cut write
    with open(path, "rb") as fh:
        fh.seek(consumed)
        (length,) = struct.unpack("<Q", fh.read(8))
    return rest >= length + 16  # the next record is all there, so it was not cut: it is damaged


def _fail(parser: argparse.ArgumentParser, message: str) -> None:
    parser.error(message)


def _save_interrupted(agent, last, ckpt_dir: pathlib.Path, args, argv, resumed=None) -> int:
    """Ctrl-C: save the agent at its last completed point as a checkpoint, say what was saved and how
    to resume, 130. (SIGINT is ignored from the first one on, so that nothing cuts this save short.)
    ``resumed``: (the file, its timesteps) the run was resumed from."""
    from eval.files import atomic_write_bytes
    from train.checkpoints import save_agent, team_timesteps

    steps, path = team_timesteps(agent), ckpt_dir / f"{args.algo}_{team_timesteps(agent)}_steps.zip"
    if getattr(agent, "_completed_timesteps", None) is None:  # an SB3 learner: every step is committed
        save_agent(agent, path)
    elif _completed(agent) and steps > (last.saved[0] if last.saved else resumed[1] if resumed else 0):
        save_agent(agent, path)  # interrupted after it completed an iteration, before the snapshot of it
    elif last.saved is not None:  # a planner: its last completed iteration
        steps, data = last.saved
        path = ckpt_dir / f"{args.algo}_{steps}_steps.zip"
        atomic_write_bytes(path, data)
    else:
        path = None
    given = list(sys.argv[1:] if argv is None else argv)
    command = " ".join(["python -m train", *[a for a in given if a not in ("--resume", "--overwrite")], "--resume"])
    if path is not None:
        what = "" if getattr(agent, "_completed_timesteps", None) is None else ", its last completed iteration"
        where = f"saved {path} ({steps} timesteps{what})"
    elif resumed is not None:
        where = f"no iteration had completed since the resume; nothing new was saved ({resumed[0]} holds {resumed[1]} timesteps)"
    else:
        where = "no iteration had completed; nothing was saved"
    print(f"interrupted: {where}; continue with: {command}", file=sys.stderr)
    return 130


def _completed(agent) -> bool:
    """Whether a planner stands at the end of an iteration it has wholly committed (its samples
    refitted, its history entry appended): saving it then holds exactly its timesteps."""
    history = getattr(agent, "history", None) or []
    return (getattr(agent, "_completed_timesteps", None) == agent.num_timesteps and len(history) == agent.iteration
            and (not history or history[-1].get("timesteps") == agent.num_timesteps))


def main(argv: list[str] | None = None) -> int:
    with first_ctrl_c_only():  # the run saves what it completed at the first Ctrl-C
        return _main_reporting(argv)


def _disk_full(exc: BaseException) -> bool:
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


def _main_reporting(argv: list[str] | None) -> int:
    # A full disk can hit TensorBoard's writer thread before (or instead of) the run's own writes:
    # the thread's error is kept and reported as the one line, never as a thread's traceback.
    full_in_thread: list[OSError] = []
    previous_hook = threading.excepthook

    def thread_hook(args) -> None:
        if _disk_full(args.exc_value):
            full_in_thread.append(args.exc_value)
        else:
            previous_hook(args)

    threading.excepthook = thread_hook
    try:
        code = _main_checked(argv)
        if full_in_thread:
            raise full_in_thread[0]
        return code
    except KeyboardInterrupt:  # before training started (training's own Ctrl-C saves and returns 130)
        # later Ctrl-Cs are ignored from here on, also where this one came before the guard took over
        # (a second one during the interpreter's exit, once its handlers are reset, killed it by the signal)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        print("interrupted before training started; nothing was saved", file=sys.stderr)
        return 130
    except OSError as exc:
        if _disk_full(exc):  # what was being written was left as it was
            full_in_thread.append(exc)  # the writer threads, still open, will fail too: keep them quiet
            print(f"python -m train: error: no space left on the device writing {exc.filename or 'a file'}; "
                  "free some space and run again with --resume", file=sys.stderr)
            return 2
        raise
    finally:  # a finished run has closed its writers; after a full disk they may still write, and fail
        if not full_in_thread:
            threading.excepthook = previous_hook


def _main_checked(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)

    import gymnasium as gym

    from train.checkpoints import Checkpoints, LastCommitted, ProgressLines, save_agent, team_timesteps

    import baselines
    import qcp_envs
    from eval.runs import limit_threads

    try:
        limit_threads()  # one thread unless QCP_THREADS says otherwise (docs/performance.md)
    except ConfigError as exc:
        _fail(parser, str(exc))
    names = baselines.algorithm_names()
    if args.algo not in names:
        _fail(parser, f"unknown algorithm {args.algo!r}; choose one of {names}")
    env_arg = args.env
    try:  # gymnasium's "module:Id" from the command line: import the module that registers a game of one's own
        args.env = qcp_envs.import_game_module(args.env)
    except ValueError as exc:
        _fail(parser, f"--env: {exc}")
    new = qcp_envs.registration.successor(args.env)
    if new is not None:
        _fail(parser, f"--env: {qcp_envs.registration.old_version_message(args.env, new)}; use --env {new}")
    if args.env not in gym.registry:
        _fail(parser, f"unknown env {args.env!r}; the qcp games are {list(qcp_envs.GAMES)} (any registered "
                      "gymnasium id is accepted; --env MODULE:ID imports the module that registers ID first)")
    try:
        hyper, config_timesteps = resolve_hyperparameters(args, names)
    except ConfigError as exc:
        _fail(parser, str(exc))
    timesteps = args.timesteps if args.timesteps is not None else config_timesteps
    if timesteps is None:
        _fail(parser, "give --timesteps N (or an experiment --config that sets the game's iterations)")
    if timesteps < 1:
        _fail(parser, f"--timesteps must be >= 1, got {timesteps}")
    if args.checkpoint_freq is not None and args.checkpoint_freq < 1:
        _fail(parser, f"--checkpoint-freq must be >= 1, got {args.checkpoint_freq}")

    if args.keep_checkpoints < 1:
        _fail(parser, f"--keep-checkpoints must be >= 1, got {args.keep_checkpoints}")
    if args.resume and args.overwrite:
        _fail(parser, "--resume continues the run in the folder and --overwrite deletes it: give one of them")
    name = args.name or f"{args.algo}_{_slug(args.env)}_s{args.seed}"
    try:
        check_file_name("--name", name)
    except ValueError as exc:
        _fail(parser, str(exc))
    run_dir = pathlib.Path(args.logdir) / name
    ckpt_dir = run_dir / "checkpoints"
    model_path = run_dir / "model.zip"
    from eval.files import atomic_write_text, check_output_dir, remove_stale_temp_files

    try:
        check_output_dir(pathlib.Path(args.logdir), "--logdir")
        check_output_dir(run_dir, "the run folder (--logdir/--name)")
    except ConfigError as exc:
        _fail(parser, str(exc))
    used = [p for p in (model_path, *ckpt_dir.glob("*_steps.zip"), *run_dir.glob(f"{args.algo}_*")) if p.exists()]
    if used and not args.resume:
        if not args.overwrite:
            _fail(parser, f"the run folder {str(run_dir)!r} already holds a run ({used[0].name}); --resume to continue "
                          "it, --overwrite to start afresh, or another --name")
        for path in used:  # only this run's own files, inside its folder
            shutil.rmtree(path) if path.is_dir() else path.unlink()
    env = gym.make(args.env)
    from qcp_envs.core import Scenario

    if not isinstance(getattr(env.unwrapped, "model", None), Scenario):
        _fail(parser, f"--env {args.env!r} is not a qcp game: every agent of the benchmark needs the game's model "
                      f"(a game of your own enters with qcp_envs.register_game); the qcp games are {list(qcp_envs.GAMES)}")

    agent, resumed = None, None
    if args.resume:
        remove_stale_temp_files(run_dir)  # of writes that were killed
        loaded = load_latest(args.algo, run_dir, env)
        if loaded:
            agent, source = loaded
            resumed = (source, team_timesteps(agent))
            print(f"resuming {name} from {source} at {team_timesteps(agent)} timesteps")
            if args.set or args.config:
                print("note: a resumed run keeps the hyperparameters it was saved with; --config/--set ignored",
                      file=sys.stderr)
        else:
            print(f"no checkpoint in {ckpt_dir}; starting {name} from scratch")
        # what a killed attempt logged after its last save is logged again from there: drop it
        truncate_tensorboard(run_dir, agent)
    if agent is None:
        try:
            agent = baselines.make_agent(args.algo, env, seed=args.seed, tensorboard_log=str(run_dir),
                                         verbose=args.verbose, **hyper)
        except TypeError as exc:
            _fail(parser, f"algorithm {args.algo!r} does not take these hyperparameters {sorted(hyper)}: {exc}")
        except ValueError as exc:  # the agents name the hyperparameter and what it takes
            _fail(parser, str(exc))
        except ImportError as exc:  # an optional extra, e.g. SuperSuit for ppo-shared
            _fail(parser, str(exc))
        try:
            import yaml

            text = yaml.safe_dump({"algo": args.algo, "env": env_arg, "seed": args.seed, "timesteps": timesteps,
                                   "hyperparameters": hyper}, sort_keys=False)
            atomic_write_text(run_dir / "config.yaml", text)
        except ImportError:  # pragma: no cover
            atomic_write_text(run_dir / "config.json", json.dumps({"hyperparameters": hyper}, indent=2))
    else:
        agent.tensorboard_log = str(run_dir)  # the same TensorBoard run continues

    last = LastCommitted()
    # the snapshot first: a Ctrl-C while a checkpoint is written has the iteration it holds
    callbacks = [last, Checkpoints(args.checkpoint_freq or max(1, timesteps // 10), ckpt_dir, args.algo,
                                   args.keep_checkpoints)]
    bar = not args.no_progress and sys.stdout.isatty()
    if not args.no_progress and not bar:  # a log file sees a line every 5% (a bar would show nothing until the end)
        callbacks.append(ProgressLines(max(1, timesteps // 20), timesteps, name))
    note = getattr(agent, "search_backend_note", None)
    if note is not None and getattr(agent, "verbose", 0) < 1:  # a verbose planner says it as it starts
        print(f"{name}: {note()}")  # which search a planner runs: compiled, or Python and why
    start = time.perf_counter()
    done = team_timesteps(agent)
    try:  # from here on a Ctrl-C saves what training completed
        if done < timesteps:
            # resumed (even from scratch): continue the run's TensorBoard folder ALGO_1, not a new ALGO_2;
            # SB3 continues the newest ALGO_<n> there is, so one must exist (a kill before learn leaves none)
            if args.resume and not any(run_dir.glob(f"{args.algo}_[0-9]*")):
                (run_dir / f"{args.algo}_1").mkdir(parents=True, exist_ok=True)
            agent.learn(total_timesteps=timesteps - done, callback=callbacks, tb_log_name=args.algo,
                        reset_num_timesteps=not args.resume, progress_bar=bar)
        else:
            print(f"{name} already has {done} >= {timesteps} timesteps; nothing to do")
        elapsed = time.perf_counter() - start
        save_agent(agent, model_path)
    except (KeyboardInterrupt, SystemError) as exc:
        if isinstance(exc, SystemError) and not ctrl_c_came():  # else numba's dispatcher hit by the Ctrl-C
            raise
        return _save_interrupted(agent, last, ckpt_dir, args, argv, resumed)
    history = getattr(agent, "history", None) or []
    if history:
        h = history[-1]
        print(f"{name}: {team_timesteps(agent)} timesteps, {len(history)} iterations, normalized reward "
              f"{h.get('normalized_reward', float('nan')):.3f}, distinct states {h.get('distinct_states', 0):.0f}, "
              f"{elapsed:.1f} s")
    print(f"TensorBoard logs: {run_dir} (tensorboard --logdir {args.logdir})")
    print(f"model saved to {model_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
