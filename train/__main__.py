"""``python -m train`` / ``qcp-train``: train one agent of the benchmark.

    python -m train --algo qcp --env qcp/DoorPassing-v0 --seed 0 --timesteps 2000 --logdir runs/
    python -m train --algo qcp --env qcp/DoorPassing-v0 --config paper \\
        --set n_simulations=32 --set policy_kwargs.max_components=6
    python -m train ... --resume          # continue from the latest checkpoint of the same run
    python -m train --algo qcp --env mygames.tiny:my/Tiny-v0 ...   # import mygames.tiny (it registers my/Tiny-v0)

Everything of a run lives in ``LOGDIR/NAME/`` (NAME defaults to ``ALGO_GAME_sSEED``):
``config.yaml`` (the resolved hyperparameters), TensorBoard logs (``ALGO_1/``; ``tensorboard
--logdir LOGDIR``), ``checkpoints/ALGO_<steps>_steps.zip`` (every ``--checkpoint-freq`` timesteps)
and the final ``model.zip``, whose path is printed at the end.

``--config`` takes either a flat mapping of hyperparameters (``--config train_qcp_door``, the packaged
``eval/experiments/train_qcp_door.yaml``) or an experiment file such as ``--config paper``, from which
the game's and algorithm's layers are taken (and the budget, when ``--timesteps`` is not given); a
packaged config is named without its folder, any other file by its path. ``--set KEY=VALUE`` overrides
(dotted keys for nested settings; values are Python / YAML literals).
"""

from __future__ import annotations

import argparse
import importlib
import io
import json
import pathlib
import re
import sys
import time
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback

from eval.configs import (ConfigError, algorithm_settings, apply_sets, check_experiment, deep_merge, game_key,
                          load_config, load_experiment)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m train", description="Train one agent of the qcp benchmark.",
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--algo", required=True, help="algorithm name in the baselines factory (python -m eval list)")
    p.add_argument("--env", required=True, help="gymnasium id, e.g. qcp/DoorPassing-v0; MODULE:ID (as in gym.make) "
                   "imports MODULE first, e.g. a game of your own: --env mygames.tiny:my/Tiny-v0")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timesteps", type=int, default=None,
                   help="total timesteps (planners: executed team steps; iterations = timesteps / n_steps); "
                        "default: the budget of an experiment --config")
    p.add_argument("--logdir", default="runs", help="root of the run folders (default: runs/)")
    p.add_argument("--name", default=None, help="run folder name (default: ALGO_GAME_sSEED)")
    p.add_argument("--config", default=None, help="YAML/TOML file of hyperparameters or an experiment file, or the "
                   "name of a packaged one (paper, train_qcp_door)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a hyperparameter, e.g. --set n_simulations=32 "
                        "--set policy_kwargs.max_components=6 (repeatable)")
    p.add_argument("--checkpoint-freq", type=int, default=None,
                   help="save a checkpoint every N timesteps (default: a tenth of the budget)")
    p.add_argument("--resume", action="store_true", help="continue from the latest checkpoint of this run")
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
                per = s["timesteps_per_iteration"] or hyper.get("n_steps")
                timesteps = None if per is None else int(s["iterations"]) * int(per)
        else:
            hyper = deep_merge({}, data)
    apply_sets(hyper, args.set)
    return hyper, timesteps


def _checkpoint_steps(path: pathlib.Path) -> int:
    m = re.search(r"_(\d+)_steps\.zip$", path.name)
    return int(m.group(1)) if m else -1


def save_agent(agent, path: pathlib.Path) -> None:
    """``agent.save`` written atomically (:func:`~eval.experiment.atomic_write_bytes`): killed at any
    moment, ``path`` is the old file or the new one, never a truncated one."""
    from eval.experiment import atomic_write_bytes

    buf = io.BytesIO()
    agent.save(buf)
    atomic_write_bytes(path, buf.getvalue())


def team_timesteps(agent) -> int:
    """The agent's timesteps in team steps, the unit of --timesteps (per-robot PPO's SB3 counter
    counts a transition per robot)."""
    return agent.num_timesteps // getattr(agent, "rows_per_team_step", 1)


class _AtCommittedMultiples(BaseCallback):
    """Calls :meth:`_at` whenever the agent's timesteps pass a multiple of ``every``, at a point
    where the agent holds exactly that many: for a planner (an agent that commits its work at
    iteration ends, ``_completed_timesteps``) the end of an iteration, for an SB3 learner any step."""

    def __init__(self, every: int) -> None:
        super().__init__()
        self.every, self.last = every, 0

    def _on_training_start(self) -> None:
        self.last = team_timesteps(self.model)

    def _on_step(self) -> bool:
        self._check()
        return True

    def _on_rollout_end(self) -> None:
        self._check()

    def _check(self) -> None:
        n = team_timesteps(self.model)
        if n // self.every > self.last // self.every and n == getattr(self.model, "_completed_timesteps", n):
            self.last = n
            self._at(n)

    def _at(self, timesteps: int) -> None:
        raise NotImplementedError


class Checkpoints(_AtCommittedMultiples):
    """Saves the agent as ``PREFIX_<N>_steps.zip`` (atomically) every ``every`` timesteps, so that a
    checkpoint holds exactly the N timesteps its name says (SB3's ``CheckpointCallback`` saves a
    planner inside an iteration it has not committed)."""

    def __init__(self, every: int, folder: pathlib.Path, prefix: str) -> None:
        super().__init__(every)
        self.folder, self.prefix = pathlib.Path(folder), prefix

    def _at(self, timesteps: int) -> None:
        save_agent(self.model, self.folder / f"{self.prefix}_{timesteps}_steps.zip")


class ProgressLines(_AtCommittedMultiples):
    """One line on stdout (flushed) every ``every`` timesteps: what a progress bar shows, for an
    output that is not a terminal (a log file, a pipe, a batch job)."""

    def __init__(self, every: int, total: int, name: str) -> None:
        super().__init__(every)
        self.total, self.name = total, name

    def _on_training_start(self) -> None:
        super()._on_training_start()
        self.first, self.start = team_timesteps(self.model), time.perf_counter()

    def _at(self, timesteps: int) -> None:
        elapsed = time.perf_counter() - self.start
        left = elapsed * (self.total - timesteps) / max(timesteps - self.first, 1)
        history = getattr(self.model, "history", None) or []
        last = (f", {len(history)} iterations, normalized reward {history[-1]['normalized_reward']:.3f}"
                if history else "")
        print(f"{self.name}: {timesteps}/{self.total} timesteps ({100 * timesteps / self.total:.0f}%){last}, "
              f"{elapsed:.1f} s, about {left:.0f} s left", flush=True)


def load_latest(algo: str, run_dir: pathlib.Path, env) -> tuple[Any, pathlib.Path] | None:
    """(agent, path) of the run's most advanced file that loads: its newest checkpoint that loads
    (a damaged one is reported and skipped) or ``model.zip``, whichever holds more timesteps."""
    import baselines

    def load(path):
        try:
            return baselines.load_agent(algo, path, env)
        except Exception as exc:  # a damaged or foreign file: say so and try the next one
            print(f"warning: cannot load {path}: {exc}", file=sys.stderr)
            return None

    found = None
    for path in sorted((run_dir / "checkpoints").glob("*_steps.zip"), key=_checkpoint_steps, reverse=True):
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
    counter, of the reward-vs-explored-states and reward-vs-simulator-steps curves (indexed by
    those counts) the points of the iterations in ``agent.history``, and everything that is not a
    scalar."""
    from tensorboard.backend.event_processing.event_file_loader import RawEventFileLoader
    from tensorboard.compat.proto.event_pb2 import Event
    from tensorboard.summary.writer.record_writer import RecordWriter

    from eval.experiment import atomic_write_bytes
    from qcp_agents.metrics import REWARD_VS_EXPLORED_TAG, REWARD_VS_SIMULATOR_TAG, TAGS

    history = (getattr(agent, "history", None) or []) if agent is not None else []
    team = team_timesteps(agent) if agent is not None else 0
    counter = agent.num_timesteps if agent is not None else 0
    points: dict[str, dict[int, int]] = {REWARD_VS_EXPLORED_TAG: {}, REWARD_VS_SIMULATOR_TAG: {}}
    for h in history:  # how many points each of these curves keeps at each x
        for tag, key in ((REWARD_VS_EXPLORED_TAG, "explored_states"), (REWARD_VS_SIMULATOR_TAG, "simulator_steps")):
            points[tag][int(h[key])] = points[tag].get(int(h[key]), 0) + 1

    def keep(tag: str, step: int) -> bool:
        if tag not in points:
            return step <= (team if tag in TAGS.values() else counter)
        left = points[tag].get(step, 0)
        points[tag][step] = left - 1
        return left > 0

    dropped = 0
    for path in sorted(pathlib.Path(folder).rglob("events.out.tfevents.*")):  # in the order they were written
        buf = io.BytesIO()
        writer, before = RecordWriter(buf), dropped
        for raw in RawEventFileLoader(str(path)).Load():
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
    env_arg = args.env
    if ":" in args.env:  # gymnasium's "module:Id": import the module that registers a game of one's own
        module, _, args.env = args.env.partition(":")
        try:
            importlib.import_module(module)
        except ImportError as exc:
            _fail(parser, f"cannot import {module!r}, the game module of --env {env_arg!r}: {exc}")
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

    name = args.name or f"{args.algo}_{_slug(args.env)}_s{args.seed}"
    run_dir = pathlib.Path(args.logdir) / name
    ckpt_dir = run_dir / "checkpoints"
    model_path = run_dir / "model.zip"
    from eval.experiment import atomic_write_text, check_output_dir, remove_stale_temp_files

    try:
        check_output_dir(pathlib.Path(args.logdir), "--logdir")
        check_output_dir(run_dir, "the run folder (--logdir/--name)")
    except ConfigError as exc:
        _fail(parser, str(exc))
    env = gym.make(args.env)

    agent = None
    if args.resume:
        remove_stale_temp_files(run_dir)  # of writes that were killed
        loaded = load_latest(args.algo, run_dir, env)
        if loaded:
            agent, source = loaded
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

    callbacks = [Checkpoints(args.checkpoint_freq or max(1, timesteps // 10), ckpt_dir, args.algo)]
    bar = not args.no_progress and sys.stdout.isatty()
    if not args.no_progress and not bar:  # a log file sees a line every 5% (a bar would show nothing until the end)
        callbacks.append(ProgressLines(max(1, timesteps // 20), timesteps, name))
    start = time.perf_counter()
    done = team_timesteps(agent)
    if done < timesteps:
        # resumed (even from scratch): continue the run's TensorBoard folder ALGO_1, not a new ALGO_2
        agent.learn(total_timesteps=timesteps - done, callback=callbacks, tb_log_name=args.algo,
                    reset_num_timesteps=not args.resume, progress_bar=bar)
    else:
        print(f"{name} already has {done} >= {timesteps} timesteps; nothing to do")
    elapsed = time.perf_counter() - start
    save_agent(agent, model_path)
    history = getattr(agent, "history", None) or []
    if history:
        h = history[-1]
        print(f"{name}: {team_timesteps(agent)} timesteps, {len(history)} iterations, normalized reward "
              f"{h.get('normalized_reward', float('nan')):.3f}, explored states {h.get('explored_states', 0):.0f}, "
              f"{elapsed:.1f} s")
    print(f"TensorBoard logs: {run_dir} (tensorboard --logdir {args.logdir})")
    print(f"model saved to {model_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
