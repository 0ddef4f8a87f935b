"""The experiment as independent runs: plan them, run them (in-process, local processes or Ray),
write their metrics atomically, and skip the ones already done.

A run is one (game, algorithm, seed). :func:`plan_runs` turns an experiment config into
:class:`RunSpec` s; :func:`run_one` (a module-level function, so spawn- and Ray-safe) builds the
agent through ``baselines.make_agent``, trains it for its budget, evaluates the final policy for
a few greedy episodes and returns its per-iteration history as records; the driver
(:func:`run_sweep`) writes each run's CSV as its result arrives (temp file + ``os.replace``), so
an interrupted sweep loses at most the runs in flight and a rerun redoes only what is missing.
A run's CSV carries a hash of its spec and of the game itself (:func:`game_fingerprint`): a CSV
from another configuration, or from an earlier version of the game under the same id, is not
taken as done.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import functools
import hashlib
import io
import json
import multiprocessing
import os
import pathlib
import re
import secrets
import shutil
import sys
import time
from typing import Any, Callable, Iterable, Mapping, Sequence

from eval.configs import ConfigError, algorithm_settings, run_seeds
from qcp_agents.metrics import HISTORY_KEYS
from qcp_envs.checks import check_file_name

#: columns that are measured times, so differ between two runs of the same spec
TIMING_COLUMNS = ["iteration_time", "run_time", "cpu_time", "wall_time"]


def is_timing_column(name: str) -> bool:
    """Measured durations (``*_time``, e.g. an agent's ``refit_time``) and the report's statistics
    of them (``wall_time_mean``, ``_lo``, ``_hi``): they differ between two runs of the same spec,
    every other column is reproducible."""
    base = re.sub(r"_(mean|lo|hi|std|iqm)$", "", name)
    return base in TIMING_COLUMNS or base.endswith("_time") or base.endswith("_seconds")
RUN_COLUMNS = ["game", "env", "algo", "seed", "run_seed", "spec_hash"]


@functools.lru_cache(maxsize=None)
def game_fingerprint(env_id: str) -> str:
    """A digest of the game itself (starts and a few steps of its model): a game changed under the
    same id (another release, an edited scenario, re-registered keywords) gets a new digest, so its
    runs and reference rows are redone rather than resumed. One model build per id and process."""
    import numpy as np

    from qcp_envs import make_model

    game = make_model(env_id)
    try:
        rng = np.random.default_rng(0)
        starts = game.sample_initial_states(rng, 4)
        actions = rng.integers(0, game.n_actions, size=(4, game.n_agents))
        nxt, reward, success = game.dynamics(starts, actions)
    finally:
        game.close()
    digest = hashlib.sha1()
    for part in (starts, nxt, reward, success.astype(np.int8)):
        digest.update(np.ascontiguousarray(part).tobytes())
    return digest.hexdigest()[:12]


def derive_seed(*parts: Any) -> int:
    """A stable 31-bit seed from the parts (same on every machine and Python)."""
    digest = hashlib.sha256("|".join(str(p) for p in parts).encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """Everything one run needs; picklable and hashable into ``spec_hash``."""

    game: str  # key in the config ("coopnav")
    env: str  # gymnasium id
    algo: str
    seed: int  # the seed index 0..n-1
    iterations: int | None
    timesteps_per_iteration: int | None
    timesteps: int | None
    hyperparameters: Mapping[str, Any]
    eval_episodes: int = 0
    tensorboard_dir: str | None = None
    plan_episodes: int = 0  # episodes acted by the searches (planners only; each step runs every agent's search)

    #: how ``run_seed`` is derived; part of ``spec_hash`` so that runs seeded another way are redone
    SEEDING = "paired"

    @property
    def run_seed(self) -> int:
        """Paired across algorithms: every algorithm's seed ``k`` of a game gets the same seed, so its
        iterations start from the same states (common random numbers: the per-iteration comparisons
        of the claims see the algorithms' differences, not different draws of start states)."""
        return derive_seed(self.game, self.seed)

    @property
    def name(self) -> str:
        return f"{self.game}/{self.algo}/seed{self.seed}"

    def spec_hash(self) -> str:
        payload = {k: v for k, v in dataclasses.asdict(self).items() if k != "tensorboard_dir"}
        payload["seeding"] = self.SEEDING
        payload["game_fingerprint"] = game_fingerprint(self.env)  # a changed game under the same id
        return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()[:16]

    def csv_path(self, out: pathlib.Path) -> pathlib.Path:
        return out / "runs" / self.game / self.algo / f"seed{self.seed}.csv"


def plan_runs(config: Mapping[str, Any], *, algorithms: Sequence[str], games: Sequence[str] | None = None,
              seeds: Sequence[int] | None = None, tensorboard_root: pathlib.Path | None = None) -> list[RunSpec]:
    """The runs of an experiment: every game x algorithm x seed (default: the seeds of the set the
    experiment runs, :func:`eval.configs.run_seeds`), seed by seed and the longest runs of a seed
    first: a sweep stopped early holds whole seeds (every game and algorithm paired) plus part of one."""
    game_keys = list(games) if games else list(config["games"])
    for g in game_keys:
        if g not in config["games"]:
            raise ConfigError(f"unknown game {g!r}; the config has {list(config['games'])}")
    seeds = list(seeds) if seeds is not None else run_seeds(config)
    specs = []
    for g in game_keys:
        env_id = config["games"][g].get("env", g)
        # episodes of the final agent: the game's counts, else the experiment's (plan: else eval's)
        episodes = int(config["games"][g].get("eval_episodes", config.get("eval_episodes", 0)))
        plan_episodes = int(config["games"][g].get("plan_episodes", config.get("plan_episodes", episodes)))
        for algo in algorithms:
            s = algorithm_settings(config, g, algo)
            for seed in seeds:
                tb = None
                if tensorboard_root is not None:
                    tb = str(tensorboard_root / g / f"{algo}_seed{seed}")
                specs.append(RunSpec(g, env_id, algo, int(seed), s["iterations"], s["timesteps_per_iteration"],
                                     s["timesteps"], s["hyperparameters"], episodes, tb, plan_episodes))

    order = {seed: i for i, seed in enumerate(seeds)}
    return sorted(specs, key=lambda spec: (order[spec.seed], -run_cost(spec)))


def run_cost(spec: RunSpec) -> float:
    """A run's planned cost in its own unit: timesteps x simulations per search (1 for a learner).
    Runs of one algorithm on one game cost about the same seconds per unit; across algorithms and
    games the rate differs (see :class:`SweepProgress`). The longest runs of a seed are started first."""
    h = spec.hyperparameters
    per_iteration = spec.timesteps_per_iteration or h.get("policy_steps", 1)
    timesteps = spec.timesteps or (spec.iterations or 1) * float(per_iteration)
    return float(timesteps) * float(h.get("n_simulations", 1))


# ---------------------------------------------------------------------- one run (in a worker)
def _limit_threads() -> None:
    """One BLAS / torch thread per run: runs are the unit of parallelism."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    try:
        import torch

        torch.set_num_threads(1)
    except Exception:  # pragma: no cover - torch is a dependency
        pass


def budget_of(spec: RunSpec, agent: Any) -> int:
    """Total timesteps of a run: explicit ``timesteps``, else iterations x (``timesteps_per_iteration``
    or the planner's ``policy_steps``, its executed steps per iteration)."""
    if spec.timesteps is not None:
        return int(spec.timesteps)
    per = spec.timesteps_per_iteration or getattr(agent, "policy_steps", None)
    if not per:
        raise ConfigError(f"{spec.name}: set timesteps_per_iteration (or timesteps) in the config: the agent has "
                          "no policy_steps to size an iteration")
    return int(spec.iterations) * int(per)


def evaluate_policy_episodes(agent: Any, env_id: str, episodes: int, seeds: Iterable[int],
                             mode: str = "predict") -> dict[str, float]:
    """Full episodes of the final agent on a fresh team env, seeded by ``seeds``: success rate
    (``info["is_success"]``), mean per-step reward and mean length, under ``eval_`` keys.

    ``mode="predict"`` acts with the greedy policy (``agent.predict_joint(obs)`` when the agent has
    it, as the SB3 learners of baselines.sb3 do, else ``agent.predict(obs, deterministic=True)``);
    ``mode="plan"`` acts with the planner's searches (``agent.plan(state)``), under ``plan_`` keys:
    how a planner's team acts, and what it executes while learning."""
    import gymnasium as gym
    import numpy as np

    if mode not in ("predict", "plan"):
        raise ValueError(f"mode must be 'predict' or 'plan', got {mode!r}")
    env = gym.make(env_id)
    if mode == "plan":
        def act(obs, episode_rng):
            return agent.plan(env.unwrapped.state, rng=episode_rng)
    else:
        joint = getattr(agent, "predict_joint", None)  # an agent acting in its own (wrapped) env maps
        if joint is None:                                # team observations to team actions with it

            def joint(obs, deterministic=True):
                return agent.predict(obs, deterministic=deterministic)[0]

        def act(obs, episode_rng):
            return joint(obs, deterministic=True)

    successes, rewards, lengths = [], [], []
    try:
        for _, seed in zip(range(episodes), seeds):
            obs, _ = env.reset(seed=int(seed))
            episode_rng = np.random.default_rng([int(seed), 1])  # the searches' own draws
            done, success, total, n = False, False, 0.0, 0
            while not done:
                obs, reward, terminated, truncated, info = env.step(act(obs, episode_rng))
                total += float(reward)
                n += 1
                success = success or bool(info.get("is_success", terminated))
                done = terminated or truncated
            successes.append(success)
            rewards.append(total / max(n, 1))
            lengths.append(n)
    finally:
        env.close()
    prefix = "eval" if mode == "predict" else "plan"
    return {f"{prefix}_success_rate": float(np.mean(successes)), f"{prefix}_episodes": len(successes),
            f"{prefix}_reward": float(np.mean(rewards)), f"{prefix}_length": float(np.mean(lengths))}


#: the distributions whose versions experiment.json records
PROVENANCE_PACKAGES = ("qcp-bench", "numpy", "gymnasium", "pettingzoo", "stable-baselines3", "torch", "scikit-learn",
                       "pybullet")


def provenance() -> dict[str, Any]:
    """What produced a result: Python and package versions (None when not installed) and, when
    qcp-bench runs from a git checkout, its commit (``git rev-parse HEAD``; None otherwise, e.g.
    from a wheel) and whether the checkout had uncommitted changes."""
    import platform
    import subprocess
    from importlib.metadata import PackageNotFoundError, version

    versions: dict[str, str | None] = {}
    for name in PROVENANCE_PACKAGES:
        try:
            versions[name] = version(name)
        except PackageNotFoundError:
            versions[name] = None
    source = pathlib.Path(__file__).resolve().parent.parent  # the checkout when eval/ is not installed

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", "-C", str(source), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    top = git("rev-parse", "--show-toplevel")
    in_checkout = top is not None and pathlib.Path(top).resolve() == source  # not a site-packages inside a repo
    commit = git("rev-parse", "HEAD") if in_checkout else None
    dirty = bool(git("status", "--porcelain", "--untracked-files=no")) if commit else None
    record = {"python": platform.python_version(), "versions": versions, "git_commit": commit, "git_dirty": dirty}
    if commit is None:
        record["git_commit_note"] = ("qcp-bench was not run from a git checkout (e.g. installed from a wheel): "
                                     "versions['qcp-bench'] names the release")
    return record


FAULT_ENV = "QCP_EVAL_FAULT_ONCE"


def _fault_once() -> None:
    """Fault injection for the tests of the retry path: when ``$QCP_EVAL_FAULT_ONCE`` names a file
    that does not exist yet, the first run to see it creates it and kills its own worker process
    (as a lost machine would); every later run proceeds."""
    marker = os.environ.get(FAULT_ENV)
    if not marker:
        return
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return
    os.close(fd)
    os._exit(17)


def train_agent(spec: RunSpec, env: Any) -> tuple[Any, int]:
    """The run's agent, made by the factory on ``env`` and trained for the run's budget (seeded by
    ``spec.run_seed``, as :func:`run_one` trains it); returns ``(agent, total timesteps)``."""
    import baselines
    from stable_baselines3.common.utils import set_random_seed

    set_random_seed(spec.run_seed)
    agent = baselines.make_agent(spec.algo, env, seed=spec.run_seed, tensorboard_log=spec.tensorboard_dir,
                                 **dict(spec.hyperparameters))
    total = budget_of(spec, agent)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(limits=1):
            agent.learn(total_timesteps=total, tb_log_name=spec.algo)
    else:  # pragma: no cover
        agent.learn(total_timesteps=total, tb_log_name=spec.algo)
    return agent, total


def plan_episode_seeds(spec: RunSpec) -> list[int]:
    """The seeds of a run's evaluation episodes (greedy and searched alike): the same for every algorithm."""
    return [derive_seed("eval", spec.game, spec.seed, k) for k in range(max(spec.eval_episodes, spec.plan_episodes))]


def run_one(spec: RunSpec) -> dict[str, Any]:
    """Train one agent for its budget; return ``{"name", "records", "run_time"}`` (no files written
    except TensorBoard logs when ``spec.tensorboard_dir`` is set)."""
    _limit_threads()
    import gymnasium as gym
    import numpy as np

    import qcp_envs  # noqa: F401  (registers the games)

    try:  # imported by the first mixture fit: a one-off cost of the worker (1.3 s), not of its first run
        import sklearn.mixture  # noqa: F401
    except ImportError:  # pragma: no cover
        pass
    _fault_once()
    start = time.perf_counter()  # the run's time, without the worker's one-off imports
    cpu_start = time.process_time()

    run_seed = spec.run_seed  # train_agent seeds everything with it
    if spec.tensorboard_dir:  # an interrupted attempt's partial logs; only ever a run's own folder
        tb = pathlib.Path(spec.tensorboard_dir)
        check_file_name("a game name", spec.game)
        check_file_name("an algorithm name", spec.algo)
        if tb.name != f"{spec.algo}_seed{spec.seed}" or tb.parent.name != spec.game:
            raise ConfigError(f"{spec.name}: refusing to clear {tb}: not the run's own TensorBoard folder")
        shutil.rmtree(tb, ignore_errors=True)
    env = gym.make(spec.env)
    agent, total = train_agent(spec, env)
    history = list(getattr(agent, "history", []))
    if not history:
        raise RuntimeError(f"{spec.name}: the agent logged no history (agent.history is empty)")
    extra: dict[str, float] = {}
    eval_seeds = plan_episode_seeds(spec)
    if spec.eval_episodes > 0:
        extra = evaluate_policy_episodes(agent, spec.env, spec.eval_episodes, eval_seeds)
    if spec.plan_episodes > 0 and callable(getattr(agent, "plan", None)):  # a planner is also scored by its searches
        extra.update(evaluate_policy_episodes(agent, spec.env, spec.plan_episodes, eval_seeds, mode="plan"))
    run_time = time.perf_counter() - start
    cpu_time = time.process_time() - cpu_start
    base = {"game": spec.game, "env": spec.env, "algo": spec.algo, "seed": spec.seed, "run_seed": run_seed,
            "spec_hash": spec.spec_hash()}
    records = []
    wall = 0.0
    for row in history:
        wall += float(row.get("iteration_time", 0.0))
        rec = {**base, **{k: row.get(k, np.nan) for k in HISTORY_KEYS},
               **{k: v for k, v in row.items() if k not in HISTORY_KEYS}, "wall_time": wall}
        records.append(rec)
    for rec in records:
        rec.update(extra)
        rec["run_time"] = run_time
        rec["cpu_time"] = cpu_time
        rec["timesteps_budget"] = total
        rec["n_iterations"] = len(records)
    env.close()
    return {"name": spec.name, "records": records, "run_time": run_time, "pid": os.getpid()}


def check_runs(specs: Sequence[RunSpec]) -> None:
    """Build the agent of every (game, algorithm) of the sweep once, with its hyperparameters, and
    size its budget: an unknown or misspelt hyperparameter, a value out of range or a missing extra
    (the agents check their arguments when built) stops the sweep before its first run, with a
    ConfigError naming the game, the algorithm and the agent's message. Costs milliseconds a pair."""
    import gymnasium as gym

    import baselines
    import qcp_envs

    checked = set()
    for spec in specs:
        if (spec.game, spec.algo) in checked:  # the seeds of a (game, algorithm) share its settings
            continue
        checked.add((spec.game, spec.algo))
        if spec.env not in gym.registry:
            raise ConfigError(f"games.{spec.game}.env: unknown gymnasium id {spec.env!r}; the qcp games are "
                              f"{list(qcp_envs.GAMES)}")
        env = gym.make(spec.env)
        try:
            agent = baselines.make_agent(spec.algo, env, seed=spec.run_seed, **dict(spec.hyperparameters))
            budget_of(spec, agent)
            agent.env.close()
        except (ValueError, TypeError, ImportError) as exc:
            raise ConfigError(f"{spec.game} / {spec.algo}: {exc}") from None
        finally:
            env.close()


def check_output_dir(path: pathlib.Path, option: str) -> pathlib.Path:
    """Create the folder ``path`` (with its parents) and write a probe file in it; a ConfigError
    naming ``option``, the path and the reason when it cannot be used (a file in the way, no
    permission, a read-only file system)."""
    path = pathlib.Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocker = next((p for p in (path, *path.parents) if p.exists() and not p.is_dir()), path)
        raise ConfigError(f"{option} {str(path)!r} cannot be created: {str(blocker)!r} is a file") from None
    except OSError as exc:
        raise ConfigError(f"{option} {str(path)!r} cannot be created: {exc.strerror or exc}") from None
    probe = path / f".qcp-bench-probe-{os.getpid()}"
    try:
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666))
        os.unlink(probe)
    except OSError as exc:
        raise ConfigError(f"{option} {str(path)!r} is not writable: {exc.strerror or exc}") from None
    return path


# ---------------------------------------------------------------------- files
def atomic_write_bytes(path: pathlib.Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder, fsync and ``os.replace``: a
    reader sees the old file or the new one, never a half-written one. The file's mode follows the
    umask, as a plain ``open(path, "w")`` would."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(6)}.tmp")
    # mode 0o666 less the umask, as open() gives (tempfile.mkstemp would make every file 0600)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def remove_stale_temp_files(folder: pathlib.Path) -> None:
    """Delete the temp files that :func:`atomic_write_bytes` left under ``folder`` when it was killed
    before its rename (the files they were for are written again)."""
    for stale in pathlib.Path(folder).rglob(".*.tmp"):
        stale.unlink(missing_ok=True)


def atomic_write_text(path: pathlib.Path, text: str) -> None:
    """:func:`atomic_write_bytes` for text (UTF-8, newlines as given)."""
    atomic_write_bytes(path, text.encode("utf-8"))


#: columns every run CSV has, with a value in every row (the learners have no dataset_size)
REQUIRED_COLUMNS = [*RUN_COLUMNS, "iteration", "timesteps", "normalized_reward", "explored_states", "new_states",
                    "simulator_steps", "iteration_time", "wall_time", "run_time", "cpu_time", "timesteps_budget",
                    "n_iterations"]
#: evaluation columns of the final row, each with a value when its episodes were played
EPISODE_COLUMNS = {"eval": ["eval_success_rate", "eval_episodes", "eval_reward", "eval_length"],
                   "plan": ["plan_success_rate", "plan_episodes", "plan_reward", "plan_length"]}


class DamagedRunFile(ValueError):
    """A run CSV that does not verify (:func:`verify_run_csv`): the message says what is wrong."""


def checksum_path(path: pathlib.Path) -> pathlib.Path:
    """The file beside a run CSV that records its SHA-256 and row count (``seed3.csv.sha256``)."""
    return path.with_name(path.name + ".sha256")


def write_run_csv(path: pathlib.Path, records: list[dict[str, Any]]) -> None:
    """The run's CSV, then its checksum record (SHA-256 of the bytes, and the row count), each
    written atomically: a reader that finds them disagree knows the CSV is not the one recorded."""
    import pandas as pd

    text = pd.DataFrame.from_records(records).to_csv(index=False)
    atomic_write_text(path, text)
    atomic_write_text(checksum_path(path), f"{hashlib.sha256(text.encode('utf-8')).hexdigest()}  {len(records)}\n")


def verify_run_csv(path: pathlib.Path, spec: RunSpec | None = None) -> "Any":
    """The run CSV at ``path`` as a DataFrame, or a :class:`DamagedRunFile` that names what is
    wrong: bytes that disagree with the checksum record beside it (when there is one: CSVs written
    before 2026-12-17 have none and are checked by their contents alone), bytes that are not a CSV,
    a missing column, a missing value, iterations that are not ``1..n_iterations``, a
    ``spec_hash`` of another spec, or a final row without the evaluation its spec asked for."""
    import pandas as pd

    path = pathlib.Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise DamagedRunFile(f"{path}: cannot be read ({exc.strerror or exc})") from None
    record = checksum_path(path)
    if record.is_file():
        try:
            digest, rows = record.read_text(encoding="utf-8").split()
            int(rows)
        except (ValueError, UnicodeDecodeError):
            raise DamagedRunFile(f"{path}: its checksum record {record.name} is damaged") from None
        if hashlib.sha256(raw).hexdigest() != digest:
            raise DamagedRunFile(f"{path}: its bytes do not match its checksum record (changed or cut)")
    try:
        frame = pd.read_csv(io.StringIO(raw.decode("utf-8")))
    except (UnicodeDecodeError, ValueError, pd.errors.ParserError) as exc:
        raise DamagedRunFile(f"{path}: not a readable CSV ({type(exc).__name__}: {str(exc)[:80]})") from None
    missing = [c for c in REQUIRED_COLUMNS if c not in frame]
    if frame.empty or missing:
        raise DamagedRunFile(f"{path}: {'no rows' if frame.empty else f'no column {missing[0]!r}'}")
    empty = [c for c in REQUIRED_COLUMNS if frame[c].isna().any()]
    if empty:
        raise DamagedRunFile(f"{path}: a missing value in column {empty[0]!r} (a cut row?)")
    n = frame["n_iterations"].iloc[0]
    if not (frame["n_iterations"] == n).all() or list(frame["iteration"]) != list(range(1, int(n) + 1)):
        raise DamagedRunFile(f"{path}: its iterations are not 1..{int(n)}")
    if spec is not None:
        if not (frame["spec_hash"].astype(str) == spec.spec_hash()).all():
            raise DamagedRunFile(f"{path}: made from another configuration (spec_hash)")
        # every agent plays greedy episodes; only planners play searched ones (their columns exist then)
        wanted = (EPISODE_COLUMNS["eval"] if spec.eval_episodes > 0 else []) + (
            EPISODE_COLUMNS["plan"] if spec.plan_episodes > 0 and "plan_success_rate" in frame else [])
        last = frame.iloc[-1]
        if any(c not in frame or pd.isna(last[c]) for c in wanted):
            raise DamagedRunFile(f"{path}: its final row lacks the evaluation episodes its spec asks for")
    return frame


def run_is_complete(spec: RunSpec, out: pathlib.Path) -> bool:
    """A run is done when its CSV exists and verifies against this very spec (:func:`verify_run_csv`)."""
    return run_problem(spec, out) is None


def run_problem(spec: RunSpec, out: pathlib.Path) -> str | None:
    """Why the run's CSV does not count as done (``"missing"`` or what is damaged), else None."""
    path = spec.csv_path(out)
    if not path.is_file():
        return "missing"
    try:
        verify_run_csv(path, spec)
    except DamagedRunFile as exc:
        return str(exc)
    return None


class FolderLock:
    """One sweep (or report) per output folder: ``.qcp-bench.lock`` holds the owner's pid, created
    exclusively; a second process refuses with a ConfigError that names the first. A lock whose
    process is gone (killed) is stale and taken over."""

    NAME = ".qcp-bench.lock"

    def __init__(self, folder: pathlib.Path, what: str = "sweep") -> None:
        self.path, self.what = pathlib.Path(folder) / self.NAME, what

    def __enter__(self) -> "FolderLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o666)
            except FileExistsError:
                owner = self._owner()
                if owner is not None and owner != os.getpid() and _alive(owner):
                    raise ConfigError(f"--out {str(self.path.parent)!r} is in use by another {self.what} (pid {owner}); "
                                      "wait for it to end, or stop it, then run again") from None
                self.path.unlink(missing_ok=True)  # stale: its process is gone
                continue
            with os.fdopen(fd, "w") as fh:
                fh.write(f"{os.getpid()}\n")
            return self
        raise ConfigError(f"--out {str(self.path.parent)!r}: cannot take its lock {self.NAME}")

    def _owner(self) -> int | None:
        try:
            return int(self.path.read_text().split()[0])
        except (OSError, ValueError, IndexError):
            return None

    def __exit__(self, *exc: Any) -> None:
        if self._owner() == os.getpid():
            self.path.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True


# ---------------------------------------------------------------------- backends
def _watch_parent(parent: int) -> None:
    """Exit when the driver is gone (killed, even by SIGKILL): no orphan runs burn CPU."""
    while True:
        time.sleep(1.0)
        if os.getppid() != parent:
            os._exit(3)


def _init_worker(parent: int | None = None) -> None:
    _limit_threads()
    if parent is not None:
        import threading

        threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()


class SweepProgress:
    """The sweep's progress bar (stderr) with an estimate of the time left that does not
    extrapolate from the first finished run: no estimate until a run has finished, then every run
    not finished yet costs its :func:`run_cost` at the seconds per unit measured on the finished
    runs (their ``run_time`` in the worker, without its start-up) of the same game and algorithm,
    else of the same algorithm, else of all, shared by the ``workers``."""

    def __init__(self, specs: Sequence[RunSpec], workers: int, disable: bool = False) -> None:
        self.pending = {s.name: s for s in specs}
        self.workers = max(1, workers)
        self.spent: dict[tuple, list[float]] = {}  # (game, algo) / (algo,) / () -> [seconds, cost]
        # a log file or a pipe gets a line every 5 % of the runs; a bar's carriage returns are for terminals
        self.total, self.finished = len(specs), 0
        self.lines = not disable and not sys.stderr.isatty()
        if self.lines:
            disable = True
        try:
            from tqdm import tqdm

            self.bar = tqdm(total=len(specs), desc="runs", unit="run", disable=disable, file=sys.stderr,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")
        except ImportError:  # pragma: no cover
            self.bar = None

    def seconds_left(self) -> float | None:
        """The estimate, or None before the first run has finished."""
        if not self.spent:
            return None
        total = 0.0
        for spec in self.pending.values():
            for key in ((spec.game, spec.algo), (spec.algo,), ()):
                if key in self.spent:
                    seconds, cost = self.spent[key]
                    total += run_cost(spec) * seconds / max(cost, 1e-12)
                    break
        return total / min(self.workers, max(len(self.pending), 1))

    def update(self, spec: RunSpec, run_time: float) -> None:
        self.pending.pop(spec.name, None)
        for key in ((spec.game, spec.algo), (spec.algo,), ()):
            spent = self.spent.setdefault(key, [0.0, 0.0])
            spent[0] += run_time
            spent[1] += run_cost(spec)
        self.finished += 1
        if self.lines and (20 * self.finished // self.total > 20 * (self.finished - 1) // self.total
                           or self.finished == self.total):
            left = self.seconds_left() if self.pending else 0.0
            print(f"runs: {self.finished}/{self.total} ({100 * self.finished / self.total:.0f}%), last {spec.name}"
                  + (f", about {time.strftime('%H:%M:%S', time.gmtime(left))} left" if self.pending and left else ""),
                  file=sys.stderr, flush=True)
        if self.bar is not None:
            left = self.seconds_left()
            self.bar.set_postfix_str(f"about {self.bar.format_interval(left)} left" if self.pending else "",
                                     refresh=False)
            self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _run_local(specs: list[RunSpec], workers: int, on_result: Callable[[RunSpec, dict], None]) -> None:
    if workers <= 1:
        for spec in specs:
            on_result(spec, run_one(spec))
        return
    ctx = multiprocessing.get_context("spawn")
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                                  initargs=(os.getpid(),))
    try:
        futures = {pool.submit(run_one, spec): spec for spec in specs}
        for fut in cf.as_completed(futures):
            try:
                result = fut.result()
            except Exception as exc:
                raise RuntimeError(f"run {futures[fut].name} failed: {type(exc).__name__}: {exc}") from exc
            on_result(futures[fut], result)
    except BaseException:  # interrupted or a run failed: stop the other runs now
        processes = list(getattr(pool, "_processes", {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for proc in processes:
            proc.terminate()
        raise
    pool.shutdown(wait=True)


def import_ray():
    try:
        import ray
    except ImportError as exc:
        raise RuntimeError("--backend ray needs Ray: pip install 'qcp-bench[ray]' (or pip install ray)") from exc
    return ray


def _run_ray(specs: list[RunSpec], address: str | None, workers: int, on_result, max_retries: int = 3) -> None:
    ray = import_ray()
    started_here = False
    if not ray.is_initialized():
        env_vars = {v: "1" for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
        kwargs: dict[str, Any] = {"runtime_env": {"env_vars": env_vars}, "log_to_driver": False}
        if address:
            ray.init(address=address, **kwargs)
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False, **kwargs)
        started_here = True
    remote = ray.remote(num_cpus=1, max_retries=max_retries, retry_exceptions=False)(run_one)
    try:
        pending = {remote.remote(spec): spec for spec in specs}
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                spec = pending.pop(ref)
                on_result(spec, ray.get(ref))
    finally:
        if started_here:
            ray.shutdown()


def run_sweep(specs: list[RunSpec], out: pathlib.Path, *, backend: str = "local", workers: int = 2,
              address: str | None = None, progress: bool = True, log: Callable[[str], None] = print,
              max_retries: int = 3) -> dict[str, Any]:
    """Run every spec whose CSV is not complete yet; write each CSV as its run finishes.
    Returns ``{"done": [...names run now], "skipped": [...], "wall_time": s}``."""
    out = pathlib.Path(out)
    remove_stale_temp_files(out)  # of writes that were killed: a run's CSV is redone, the report rewritten
    problems = {s.name: run_problem(s, out) for s in specs}
    todo = [s for s in specs if problems[s.name] is not None]
    skipped = [s.name for s in specs if s not in todo]
    for s in todo:
        if problems[s.name] != "missing" and "another configuration" not in problems[s.name]:
            log(f"redoing {s.name}: {problems[s.name]}")
    if skipped:
        log(f"{len(skipped)} of {len(specs)} runs already complete in {out}; running the other {len(todo)}")
    done: list[str] = []
    times: dict[str, float] = {}

    if backend not in ("local", "ray"):
        raise ConfigError(f"unknown backend {backend!r}; use 'local' or 'ray'")
    bar = SweepProgress(todo, workers, disable=not progress)

    def on_result(spec: RunSpec, result: dict) -> None:
        write_run_csv(spec.csv_path(out), result["records"])
        done.append(spec.name)
        times[spec.name] = result["run_time"]
        bar.update(spec, result["run_time"])

    start = time.perf_counter()
    try:
        if todo and backend == "local":
            _run_local(todo, workers, on_result)
        elif todo:
            _run_ray(todo, address, workers, on_result, max_retries=max_retries)
    finally:
        bar.close()
    return {"done": done, "skipped": skipped, "wall_time": time.perf_counter() - start, "run_times": times}


def combine(specs: list[RunSpec], out: pathlib.Path) -> "Any":
    """All runs' CSVs as one DataFrame (written atomically to ``out/metrics.csv``)."""
    import pandas as pd

    frames = []
    for s in specs:
        if s.csv_path(out).is_file():
            try:
                frames.append(verify_run_csv(s.csv_path(out), s))
            except DamagedRunFile as exc:  # never counted: the next sweep redoes it
                print(f"warning: left out of the report: {exc}", file=sys.stderr)
    if not frames:
        raise RuntimeError(f"no run CSVs under {out / 'runs'}")
    frame = pd.concat(frames, ignore_index=True)
    atomic_write_text(out / "metrics.csv", frame.to_csv(index=False))
    return frame


__all__ = ["RunSpec", "plan_runs", "run_cost", "SweepProgress", "check_runs", "check_output_dir", "run_one",
           "run_sweep", "combine", "derive_seed", "atomic_write_text", "atomic_write_bytes", "remove_stale_temp_files",
           "run_is_complete", "run_problem", "FolderLock", "verify_run_csv", "DamagedRunFile", "write_run_csv", "checksum_path", "budget_of", "TIMING_COLUMNS", "is_timing_column"]
