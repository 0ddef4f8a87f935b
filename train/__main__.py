"""``python -m train`` / ``qcp-train``: train one agent of the benchmark.

    python -m train --algo qcp --env qcp/DoorPassing-v0 --seed 0 --timesteps 2000 --logdir runs/
    python -m train --algo qcp --env qcp/DoorPassing-v0 --config eval/experiments/paper.yaml \\
        --set n_simulations=32 --set policy_kwargs.max_components=6
    python -m train ... --resume          # continue from the latest checkpoint of the same run

Everything of a run lives in ``LOGDIR/NAME/`` (NAME defaults to ``ALGO_GAME_sSEED``):
``config.yaml`` (the resolved hyperparameters), TensorBoard logs (``ALGO_1/``; ``tensorboard
--logdir LOGDIR``), ``checkpoints/ALGO_<steps>_steps.zip`` (every ``--checkpoint-freq`` timesteps)
and the final ``model.zip``, whose path is printed at the end.

``--config`` takes either a flat mapping of hyperparameters (``eval/experiments/train_qcp_door.yaml``) or
an experiment file such as ``eval/experiments/paper.yaml``, from which the game's and algorithm's layers
are taken (and the budget, when ``--timesteps`` is not given). ``--set KEY=VALUE`` overrides
(dotted keys for nested settings; values are Python / YAML literals).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import sys
import time
from typing import Any

from eval.configs import (ConfigError, algorithm_settings, apply_sets, deep_merge, game_key, load_config,
                          load_experiment)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train", description="Train one agent of the qcp benchmark.",
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--algo", required=True, help="algorithm name in the baselines factory (python -m eval list)")
    p.add_argument("--env", required=True, help="gymnasium id, e.g. qcp/DoorPassing-v0")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timesteps", type=int, default=None,
                   help="total timesteps (planners: executed team steps; iterations = timesteps / n_steps); "
                        "default: the budget of an experiment --config")
    p.add_argument("--logdir", default="runs", help="root of the run folders (default: runs/)")
    p.add_argument("--name", default=None, help="run folder name (default: ALGO_GAME_sSEED)")
    p.add_argument("--config", default=None, help="YAML/TOML file of hyperparameters or an experiment file")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a hyperparameter, e.g. --set n_simulations=32 "
                        "--set policy_kwargs.max_components=6 (repeatable)")
    p.add_argument("--checkpoint-freq", type=int, default=None,
                   help="save a checkpoint every N timesteps (default: a tenth of the budget)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint of this run")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--verbose", type=int, default=0)
    return p


def _slug(env_id: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "-", env_id.split("/")[-1]).strip("-")


def resolve_hyperparameters(args) -> tuple[dict[str, Any], int | None]:
    """(hyperparameters, timesteps from the config or None) from --config and --set."""
    hyper: dict[str, Any] = {}
    timesteps = None
    if args.config:
        data = load_config(args.config)
        if "games" in data:  # an experiment file
            config = load_experiment(args.config)
            s = algorithm_settings(config, game_key(config, args.env), args.algo)
            hyper = s["hyperparameters"]
            if s["timesteps"] is not None:
                timesteps = s["timesteps"]
            elif s["iterations"] is not None:
                per = s["timesteps_per_iteration"] or hyper.get("n_steps")
                timesteps = None if per is None else int(s["iterations"]) * int(per)
        else:
            hyper = deep_merge({}, data)
    apply_sets(hyper, args.set)
    return hyper, timesteps


def _checkpoint_steps(path: pathlib.Path) -> int:
    m = re.search(r"_(\d+)_steps\.zip$", path.name)
    return int(m.group(1)) if m else -1


def latest_checkpoint(run_dir: pathlib.Path) -> pathlib.Path | None:
    ckpts = sorted((run_dir / "checkpoints").glob("*_steps.zip"), key=_checkpoint_steps)
    return ckpts[-1] if ckpts else None


def _fail(parser: argparse.ArgumentParser, message: str) -> None:
    parser.error(message)


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)

    import gymnasium as gym

    import baselines
    import qcp_envs

    names = baselines.algorithm_names()
    if args.algo not in names:
        _fail(parser, f"unknown algorithm {args.algo!r}; choose one of {names}")
    if args.env not in gym.registry:
        _fail(parser, f"unknown env {args.env!r}; the qcp games are {list(qcp_envs.GAMES)} "
                      "(any registered gymnasium id is accepted)")
    try:
        hyper, config_timesteps = resolve_hyperparameters(args)
    except ConfigError as exc:
        _fail(parser, str(exc))
    timesteps = args.timesteps if args.timesteps is not None else config_timesteps
    if timesteps is None:
        _fail(parser, "give --timesteps N (or an experiment --config that sets the game's iterations)")
    if timesteps < 1:
        _fail(parser, f"--timesteps must be >= 1, got {timesteps}")
    if args.checkpoint_freq is not None and args.checkpoint_freq < 1:
        _fail(parser, f"--checkpoint-freq must be >= 1, got {args.checkpoint_freq}")

    from stable_baselines3.common.callbacks import CheckpointCallback

    name = args.name or f"{args.algo}_{_slug(args.env)}_s{args.seed}"
    run_dir = pathlib.Path(args.logdir) / name
    ckpt_dir = run_dir / "checkpoints"
    model_path = run_dir / "model.zip"
    env = gym.make(args.env)

    agent = None
    fresh = True
    if args.resume:
        candidates = []
        ckpt = latest_checkpoint(run_dir)
        if ckpt is not None:
            candidates.append(ckpt)
        if model_path.is_file():
            candidates.append(model_path)
        loaded = []
        for path in candidates:
            try:
                loaded.append((baselines.load_agent(args.algo, path, env), path))
            except Exception as exc:  # a corrupt file: say so and use the other candidate
                print(f"warning: cannot load {path}: {exc}", file=sys.stderr)
        if loaded:
            agent, source = max(loaded, key=lambda p: (p[0].num_timesteps, p[1] == model_path))
            fresh = False
            print(f"resuming {name} from {source} at {agent.num_timesteps} timesteps")
            if args.set or args.config:
                print("note: a resumed run keeps the hyperparameters it was saved with; --config/--set ignored",
                      file=sys.stderr)
            if source == model_path and agent.num_timesteps >= timesteps:
                print(f"{name} already has {agent.num_timesteps} >= {timesteps} timesteps; nothing to do")
                print(f"model saved to {model_path}")
                return 0
        else:
            print(f"no checkpoint in {ckpt_dir}; starting {name} from scratch")
    if agent is None:
        try:
            agent = baselines.make_agent(args.algo, env, seed=args.seed, tensorboard_log=str(run_dir),
                                         verbose=args.verbose, **hyper)
        except TypeError as exc:
            _fail(parser, f"algorithm {args.algo!r} does not take these hyperparameters {sorted(hyper)}: {exc}")
        except ValueError as exc:
            _fail(parser, f"bad hyperparameter for {args.algo!r}: {exc}")
        run_dir.mkdir(parents=True, exist_ok=True)
        from eval.experiment import atomic_write_text

        try:
            import yaml

            text = yaml.safe_dump({"algo": args.algo, "env": args.env, "seed": args.seed, "timesteps": timesteps,
                                   "hyperparameters": hyper}, sort_keys=False)
            atomic_write_text(run_dir / "config.yaml", text)
        except ImportError:  # pragma: no cover
            atomic_write_text(run_dir / "config.json", json.dumps({"hyperparameters": hyper}, indent=2))
    else:
        agent.tensorboard_log = str(run_dir)  # the same TensorBoard run continues

    freq = args.checkpoint_freq or max(1, timesteps // 10)
    checkpoint = CheckpointCallback(save_freq=freq, save_path=str(ckpt_dir), name_prefix=args.algo)
    start = time.perf_counter()
    first = True
    # learn() until the budget is met. A planner resumed from a checkpoint taken inside an
    # iteration restarts that iteration, so one call may stop one iteration short: loop.
    while first or agent.num_timesteps < timesteps:
        before = agent.num_timesteps
        remaining = max(timesteps - agent.num_timesteps, 1)
        agent.learn(total_timesteps=remaining, callback=checkpoint, tb_log_name=args.algo,
                    reset_num_timesteps=fresh and first, progress_bar=not args.no_progress)
        first = False
        if agent.num_timesteps <= before:  # no progress: do not spin
            break
    elapsed = time.perf_counter() - start
    tmp = run_dir / ".model.tmp.zip"  # atomic: a crash never leaves a half-written model.zip
    agent.save(tmp)
    os.replace(tmp, model_path)
    history = getattr(agent, "history", None) or []
    if history:
        h = history[-1]
        print(f"{name}: {agent.num_timesteps} timesteps, {len(history)} iterations, normalized reward "
              f"{h.get('normalized_reward', float('nan')):.3f}, explored states {h.get('explored_states', 0):.0f}, "
              f"{elapsed:.1f} s")
    print(f"TensorBoard logs: {run_dir} (tensorboard --logdir {args.logdir})")
    print(f"model saved to {model_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
